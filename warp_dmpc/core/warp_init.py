"""Warp's initialisation without its start-up chatter, in the CLI's process and in its workers."""

from __future__ import annotations

import os
import sys

import warp as wp


def init_warp_quietly(log_level: int | None = None) -> None:
    """Initialise Warp without its banner and without the CUDA driver's absence, which its native
    library writes to stderr on a machine without a GPU (every command runs on the CPU). A failure
    still raises, with its message."""
    wp.config.log_level = wp.LOG_WARNING if log_level is None else log_level
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            wp.init()  # initialised once
    finally:
        os.dup2(saved, 2)
        os.close(saved)
