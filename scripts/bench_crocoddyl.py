"""The C++ anchor of `dmpc bench mpc`: Crocoddyl's BoxFDDP on the UR5 of example-robot-data,
N = 30 stages of 10 ms, tracking a flange circle (scenario a's: radius 0.15 m, period 4 s) with
state and torque regularisation, warm-started from the shifted plan, one iteration per replan,
one thread. Crocoddyl 3.2.1 needs pinocchio 4.0.0 (shared/FACTS.md), so it runs in a virtual
environment of its own, not the project's:

    python3 -m venv /tmp/croc
    /tmp/croc/bin/pip install crocoddyl "pin==4.0.0" "libpinocchio==4.0.0" example-robot-data
    /tmp/croc/bin/python scripts/bench_crocoddyl.py docs/results/mpc/bench_crocoddyl.json
"""

from __future__ import annotations

import json
import sys
import time

import crocoddyl
import example_robot_data
import numpy as np
import pinocchio

N, DT = 30, 0.01
REPLANS = int(sys.argv[2]) if len(sys.argv) > 2 else 1000


def main(out: str | None) -> dict:
    robot = example_robot_data.load("ur5")
    model = robot.model
    data = model.createData()
    q0 = np.array([0.0, -1.2, 1.6, -1.9, -1.57, 0.0])
    pinocchio.framesForwardKinematics(model, data, q0)
    tool = model.getFrameId("tool0")
    centre = data.oMf[tool].translation.copy()
    state = crocoddyl.StateMultibody(model)
    actuation = crocoddyl.ActuationModelFull(state)
    lo, hi = -model.effortLimit, model.effortLimit

    def target(t):
        return centre + 0.15 * np.array([np.cos(2 * np.pi * t / 4.0) - 1.0, 0.0, np.sin(2 * np.pi * t / 4.0)])

    def stage(t, terminal=False):
        costs = crocoddyl.CostModelSum(state)
        track = crocoddyl.CostModelResidual(state, crocoddyl.ResidualModelFrameTranslation(state, tool, target(t)))
        costs.addCost("track", track, 1e4)
        costs.addCost("x", crocoddyl.CostModelResidual(state, crocoddyl.ResidualModelState(state)), 1e-2)
        if not terminal:
            costs.addCost("u", crocoddyl.CostModelResidual(state, crocoddyl.ResidualModelControlGrav(state)), 1e-4)
        diff = crocoddyl.DifferentialActionModelFreeFwdDynamics(state, actuation, costs)
        action = crocoddyl.IntegratedActionModelEuler(diff, 0.0 if terminal else DT)
        action.u_lb, action.u_ub = lo, hi
        return action

    x0 = np.concatenate([q0, np.zeros(6)])
    problem = crocoddyl.ShootingProblem(x0, [stage(i * DT) for i in range(N)], stage(N * DT, True))
    solver = crocoddyl.SolverBoxFDDP(problem)
    solver.solve([x0] * (N + 1), [np.zeros(6)] * N, 100)  # the first plan, converged
    seconds, derivatives = [], []
    xs, us = list(solver.xs), list(solver.us)
    for k in range(1, REPLANS + 1):
        x0 = np.array(xs[1])
        problem.x0 = x0
        for i in range(N):  # the targets move on a stage
            problem.runningModels[i].differential.costs.costs["track"].cost.residual.reference = target((k + i) * DT)
        problem.terminalModel.differential.costs.costs["track"].cost.residual.reference = target((k + N) * DT)
        xs = [x0] + xs[2:] + [xs[-1]]
        us = us[1:] + [us[-1]]
        start = time.perf_counter()
        solver.solve(xs, us, 1, False)
        seconds.append(time.perf_counter() - start)
        start = time.perf_counter()
        problem.calcDiff(solver.xs, solver.us)
        derivatives.append(time.perf_counter() - start)
        xs, us = list(solver.xs), list(solver.us)
    ms, dms = np.asarray(seconds[5:]) * 1e3, np.asarray(derivatives[5:]) * 1e3
    result = {"solver": "crocoddyl BoxFDDP, one warm-started iteration", "crocoddyl": crocoddyl.__version__,
              "pinocchio": pinocchio.__version__, "horizon": N, "dt_mpc": DT, "replans": len(ms),
              "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
              "derivatives_p50_ms": float(np.percentile(dms, 50))}
    print(json.dumps(result, indent=2))
    if out:
        with open(out, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else None)
