"""Warp kernel of the modified state observer (METHOD section 4). Only kernels live here."""

import warp as wp


@wp.kernel
def observer_step_kernel(
    x: wp.array2d(dtype=wp.float64),  # [K, 2n] measured state (q, qd) at step k
    x_hat: wp.array2d(dtype=wp.float64),  # [K, 2n] observer state at step k
    qdd_model: wp.array2d(dtype=wp.float64),  # [K, n] the model's acceleration at (x, u): nominal or B u only
    f_hat: wp.array2d(dtype=wp.float64),  # [K, n] the network's acceleration estimate at x
    gain: wp.array(dtype=wp.float64),  # [2n] diagonal of K_o
    dt: wp.float64,
    x_hat_next: wp.array2d(dtype=wp.float64),  # [K, 2n] observer state at step k + 1
):
    """x_hat' = x_hat + dt (f(x) + B u + (0, f_hat) + K_o (x - x_hat)); launched over (K, 2n).

    Position rows integrate the measured velocity, velocity rows the model's acceleration plus
    the learned part: the observer error then obeys e' = f_check - f_hat - K_o e, so it measures
    what f_hat still gets wrong without any acceleration measurement."""
    k, i = wp.tid()
    n = qdd_model.shape[1]
    drift = wp.float64(0.0)
    if i < n:
        drift = x[k, n + i]
    else:
        drift = qdd_model[k, i - n] + f_hat[k, i - n]
    x_hat_next[k, i] = x_hat[k, i] + dt * (drift + gain[i] * (x[k, i] - x_hat[k, i]))
