"""warp-dmpc: self-adaptive robust deep MPC for robot arms on differentiable Warp dynamics."""

__version__ = "0.1.0"
