"""The arm's rigid-body dynamics on Warp: kernels (`kernels.py`, only Warp code), their launchers
and the torch autograd bridge (`arm.py`), and newton as an independent reference."""

from warp_dmpc.dynamics.arm import ArmDynamics, Kinematics, PointEvaluation, RolloutProblem, rollout_torch

__all__ = ["ArmDynamics", "Kinematics", "PointEvaluation", "RolloutProblem", "rollout_torch"]
