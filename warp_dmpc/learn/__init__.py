"""Offline learning: f_hat from datasets, V_hat by Algorithm 1, and their checkpoints."""
