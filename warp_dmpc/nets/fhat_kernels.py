"""f_hat's MLP as Warp functions: the forward pass and its vector-Jacobian product, on weights
copied from the torch `UncertaintyNet` into one flat array (`fhat.net_params`). The kernels that
call them (the prediction model's rollout, planning/prediction_kernels.py) compile them into their
own module. Only `@wp.func` and `@wp.struct` live here; checked against torch in
tests/nets/test_fhat.py.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

F64 = wp.float64

# Activation codes, in the order of `warp_dmpc.nets.fhat.ACTIVATIONS`.
TANH, RELU, ELU, SILU, SOFTPLUS = 0, 1, 2, 3, 4


@wp.struct
class NetParams:
    """An MLP from the features (sin q, cos q, qd) [3n] to f_hat [n]; layers = 0: no network.

    Layer l maps sizes[l] inputs to sizes[l+1] outputs; its weights (row-major [out, in]) start at
    weights[offsets[l]] and its biases follow them. Every layer's input is kept in the `post`
    scratch at act_offsets[l] (the features at 0), the hidden pre-activations in `pre` likewise."""

    weights: wp.array(dtype=wp.float64)
    offsets: wp.array(dtype=int)  # [L]
    sizes: wp.array(dtype=int)  # [L + 1]
    act_offsets: wp.array(dtype=int)  # [L]
    layers: int
    activation: int
    scale: wp.float64  # rad/s^2 per unit of the last layer's output


@wp.func
def activate(code: int, z: wp.float64):
    if code == TANH:
        return wp.tanh(z)
    if code == RELU:
        return wp.max(z, F64(0.0))
    if code == ELU:
        if z > F64(0.0):
            return z
        return wp.exp(z) - F64(1.0)
    if code == SILU:
        return z / (F64(1.0) + wp.exp(-z))
    return wp.log(F64(1.0) + wp.exp(-wp.abs(z))) + wp.max(z, F64(0.0))  # softplus, overflow-safe


@wp.func
def activation_slope(code: int, z: wp.float64, y: wp.float64):
    if code == TANH:
        return F64(1.0) - y * y
    if code == RELU:
        if z > F64(0.0):
            return F64(1.0)
        return F64(0.0)
    if code == ELU:
        if z > F64(0.0):
            return F64(1.0)
        return y + F64(1.0)
    sig = F64(1.0) / (F64(1.0) + wp.exp(-z))
    if code == SILU:
        return sig * (F64(1.0) + z * (F64(1.0) - sig))
    return sig


@wp.func
def mlp_forward(
    net: NetParams,
    x: wp.array3d(dtype=wp.float64),
    k: int,
    t: int,
    n: int,
    pre: wp.array3d(dtype=wp.float64),  # [K, T, H]
    post: wp.array3d(dtype=wp.float64),  # [K, T, H]
    f_hat: wp.array3d(dtype=wp.float64),  # [K, T, n] out
):
    for i in range(n):
        post[k, t, i] = wp.sin(x[k, t, i])
        post[k, t, n + i] = wp.cos(x[k, t, i])
        post[k, t, 2 * n + i] = x[k, t, n + i]
    last = net.layers - 1
    for l in range(net.layers):
        fan_in = net.sizes[l]
        fan_out = net.sizes[l + 1]
        w0 = net.offsets[l]
        b0 = w0 + fan_in * fan_out
        a_in = net.act_offsets[l]
        a_out = a_in + fan_in
        for o in range(fan_out):
            z = net.weights[b0 + o]
            row = w0 + o * fan_in
            for i in range(fan_in):
                z += net.weights[row + i] * post[k, t, a_in + i]
            if l == last:
                f_hat[k, t, o] = net.scale * z
            else:
                pre[k, t, a_out + o] = z
                post[k, t, a_out + o] = activate(net.activation, z)


@wp.func
def mlp_vjp(
    net: NetParams,
    x: wp.array3d(dtype=wp.float64),
    k: int,
    t: int,
    n: int,
    pre: wp.array3d(dtype=wp.float64),
    post: wp.array3d(dtype=wp.float64),
    f_bar: wp.array3d(dtype=wp.float64),  # [K, T, n] the adjoint of f_hat[k, t]
    buf: wp.array3d(dtype=wp.float64),  # [K, 2, widest layer] scratch
    adj_x: wp.array3d(dtype=wp.float64),  # [K, T+1, 2n] out: f_bar^T df_hat/dx added at t
):
    cur = int(0)
    for o in range(n):
        buf[k, 0, o] = net.scale * f_bar[k, t, o]
    for j in range(net.layers):
        l = net.layers - 1 - j
        fan_in = net.sizes[l]
        fan_out = net.sizes[l + 1]
        w0 = net.offsets[l]
        a_in = net.act_offsets[l]
        nxt = 1 - cur
        for i in range(fan_in):
            g = F64(0.0)
            for o in range(fan_out):
                g += net.weights[w0 + o * fan_in + i] * buf[k, cur, o]
            if l > 0:  # through the activation that produced this layer's input
                g = g * activation_slope(net.activation, pre[k, t, a_in + i], post[k, t, a_in + i])
            buf[k, nxt, i] = g
        cur = nxt
    for i in range(n):
        q = x[k, t, i]
        adj_x[k, t, i] = adj_x[k, t, i] + buf[k, cur, i] * wp.cos(q) - buf[k, cur, n + i] * wp.sin(q)
        adj_x[k, t, n + i] = adj_x[k, t, n + i] + buf[k, cur, 2 * n + i]
