"""The Gauss-Newton solvers' constraint rows (planning/constraints.py): the joint rows are the cost
kernels' own tightened values, the task-space rows' Jacobians match central differences, and the
flange site names its point."""

import numpy as np

from warp_dmpc.core.constraints import TaskConstraint
from warp_dmpc.planning.constraints import StageConstraints
from warp_dmpc.planning.cost import CostConfig, RolloutCost

N = 5


def test_joint_rows_are_the_cost_kernels_values(robots, cpu_dynamics, rng):
    """Positions and speeds with w_bar > 0 (tightened): each row equals the kernel's g of its kind,
    the speed rows' larger one its |qd| row. Bound 1e-12."""
    r, dyn = robots["ur5e"], cpu_dynamics["ur5e"]
    n = r.n
    cost = CostConfig(w_bar=0.01)
    rows = StageConstraints(dyn, cost, N)
    x = np.concatenate([r.home_q + rng.normal(0, 2, (N + 1, n)), rng.normal(0, 3, (N + 1, n))], 1)
    g = rows.evaluate(x, jacobian=False)
    kernel = RolloutCost(r, cost, 1, N)
    kernel.set_inputs(x[None], np.zeros((1, N, n)), x[None], np.zeros((1, 2 * n)), np.zeros((1, n)))
    kernel.launch()
    ref = kernel.constraint.numpy()[0]  # [N, 4n]: upper, lower, speed, torque
    for j in range(n):
        upper = rows.names.index(f"{r.joint_names[j]} upper position limit")
        lower = rows.names.index(f"{r.joint_names[j]} lower position limit")
        speed = rows.names.index(f"{r.joint_names[j]} speed limit")
        np.testing.assert_allclose(g[:N, upper], ref[:, j], atol=1e-12)
        np.testing.assert_allclose(g[:N, lower], ref[:, n + j], atol=1e-12)
        np.testing.assert_allclose(np.maximum(g[:N, speed], g[:N, speed + 1]), ref[:, 2 * n + j], atol=1e-12)


def test_task_rows_and_jacobians(robots, cpu_dynamics, rng):
    """Half-spaces on the flange site and on the forearm: values from the Warp kinematics (the
    flange's is offset - normal . flange_pos), Jacobians against central differences (bound 1e-7
    relative: measured about 1e-10)."""
    r, dyn = robots["ur5e"], cpu_dynamics["ur5e"]
    n = r.n
    normal = np.array([0.3, -0.2, 1.0])
    task = (TaskConstraint(link=r.flange_site, normal=tuple(normal), offset=0.1),
            TaskConstraint(link=r.link_names[2], point=(0.1, 0.0, 0.05), normal=(1, 0, 0), offset=-0.4))
    rows = StageConstraints(dyn, CostConfig(constraints=task), N)
    q = r.home_q + rng.normal(0, 0.4, (N + 1, n))
    x = np.concatenate([q, np.zeros((N + 1, n))], 1)
    g, G = rows.evaluate(x)
    flange = dyn.kinematics(q).flange_pos
    unit = normal / np.linalg.norm(normal)
    np.testing.assert_allclose(g[:, -2], 0.1 - flange @ unit, atol=1e-12)  # w_bar = 0: untightened
    eps = 1e-6
    for i in range(N + 1):
        for j in range(n):
            up, down = x.copy(), x.copy()
            up[i, j] += eps
            down[i, j] -= eps
            fd = (rows.evaluate(up, jacobian=False)[i, -2:] - rows.evaluate(down, jacobian=False)[i, -2:]) / (2 * eps)
            assert np.abs(G[i, -2:, j] - fd).max() <= 1e-7 * max(1.0, np.abs(fd).max())
    assert np.all(G[:, -2:, n:] == 0)  # positions only
    assert np.all(G[:, -1, 3:n] == 0)  # the forearm's point does not move with the wrist


def test_task_tightening_defaults_to_the_lever_arms(robots, cpu_dynamics):
    """Default c of a half-space: sum_j c_q |axis_j x (p - anchor_j)| at home, which is positive
    for the flange and grows the margin with the tube."""
    r, dyn = robots["ur5e"], cpu_dynamics["ur5e"]
    cost = CostConfig(w_bar=0.01, constraints=(TaskConstraint(link=r.flange_site, offset=-1.0),))
    rows = StageConstraints(dyn, cost, N)
    x = np.tile(np.concatenate([r.home_q, np.zeros(n := r.n)]), (N + 1, 1))
    g = rows.evaluate(x, jacobian=False)[:, -1]
    assert np.all(np.diff(g) > 0)  # tighter with every stage
    c = (g[1] - g[0]) / rows.margin[1]
    assert 0.01 < c < 0.5 * n  # c_q = 0.05 times lever arms under a metre each
