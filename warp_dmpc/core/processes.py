"""What every child process of the project does first (generate's and evaluate's workers, the
real-time runtime's planner)."""

from __future__ import annotations

import ctypes
import os
import signal
import sys

import torch
from threadpoolctl import threadpool_limits

from warp_dmpc.core.warp_init import init_warp_quietly


def die_with_parent(parent: int) -> None:
    """The kernel kills this process when its parent (pid `parent`) dies (Linux's
    PR_SET_PDEATHSIG), so a killed run leaves no worker writing or planning on."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before the line above
        os._exit(1)


def start_worker(parent: int, log_level: int | None = None) -> None:
    """A spawned worker's initializer: it dies with its parent, Warp starts as in the parent,
    quietly (no banner, no note of the CUDA driver's absence on a machine without a GPU), and its
    linear algebra runs on one thread: the workers are the parallelism, and BLAS's own threads
    beside them contend for the cores (measured: two Panda deep-MPC episodes side by side replanned
    in 10-13 ms p50 with two BLAS threads each, 4.7-4.8 ms with one)."""
    die_with_parent(parent)
    init_warp_quietly(log_level)
    threadpool_limits(limits=1)
    torch.set_num_threads(1)
