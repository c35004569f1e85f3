"""What every child process of the project does first (generate's and evaluate's workers, the
real-time runtime's planner)."""

from __future__ import annotations

import ctypes
import os
import signal
import sys


def die_with_parent(parent: int) -> None:
    """The kernel kills this process when its parent (pid `parent`) dies (Linux's
    PR_SET_PDEATHSIG), so a killed run leaves no worker writing or planning on."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before the line above
        os._exit(1)
