"""Planners: the `Planner` protocol; the one MPC cost and constraint definition (with its Warp
kernels and the Gauss-Newton solvers' constraint rows); the prediction model (nominal + f_hat)
with its stage Jacobians; the solvers: SQP-RTI (the default), constrained iLQR, the gradient MPC
(Adam) and MPPI; the robustness constants."""
