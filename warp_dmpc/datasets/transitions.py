"""The torch Dataset of training transitions made by TrajectoryDataset.transitions().

Kept apart from store.py so that writing and reading datasets never imports torch.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset


class TransitionDataset(Dataset):
    """In-memory transitions (x, u, x_next, disturbance), all float32 tensors.

    x [N, 2n] = concat(q, qd) at step k, u [N, n] = tau (commanded) at step k,
    x_next [N, 2n] = concat(q, qd) at step k + 1 of the same episode,
    disturbance [N, n] = tau_mismatch at step k. `episode` [N] (int64) is the episode each
    transition comes from, for splitting by episode.
    """

    def __init__(self, x: np.ndarray, u: np.ndarray, x_next: np.ndarray, disturbance: np.ndarray,
                 episode: np.ndarray):  # fmt: skip
        self.x = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
        self.u = torch.from_numpy(np.ascontiguousarray(u, dtype=np.float32))
        self.x_next = torch.from_numpy(np.ascontiguousarray(x_next, dtype=np.float32))
        self.disturbance = torch.from_numpy(np.ascontiguousarray(disturbance, dtype=np.float32))
        self.episode = torch.from_numpy(np.ascontiguousarray(episode, dtype=np.int64))

    def __len__(self) -> int:
        return self.x.shape[0]

    def __getitem__(self, i):
        return self.x[i], self.u[i], self.x_next[i], self.disturbance[i]

    @property
    def tensors(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(x, u, x_next, disturbance) for the whole set, for full-batch work."""
        return self.x, self.u, self.x_next, self.disturbance
