"""Planners: the `Planner` protocol; the one MPC cost and constraint definition (with its Warp
kernels); the prediction model (nominal + f_hat); the gradient MPC and MPPI; the robustness
constants."""
