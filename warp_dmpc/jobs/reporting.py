"""What every job's report shares: its run directory and the paper's Fig. 2 layout of tracking
errors."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

from warp_dmpc.core.errors import DmpcError

matplotlib.use("Agg")  # files only, never a window
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)


def out_dir(out) -> Path:
    """The run directory `out`, created (with its parents) or a one-line error."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DmpcError(f"cannot create {out}: {exc.strerror or exc}") from None
    return out


def plot_tracking_errors(path: Path, scenarios, curves: dict, lines) -> None:
    """The paper's Fig. 2 layout: one panel per scenario, the flange error (log scale) of each
    (label, line style) in `lines` from curves[(scenario name, label)] = (t, error in m), the
    disturbance onsets marked."""
    cols = min(3, len(scenarios))
    rows = (len(scenarios) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.7 * cols, 3.3 * rows), squeeze=False)
    for ax, s in zip(axes.flat, scenarios):
        for label, style in lines:
            if (s.name, label) not in curves:  # an episode that diverged has no curve
                continue
            t, e = curves[(s.name, label)]
            ax.semilogy(t, np.maximum(e * 1e3, 1e-4), style, lw=0.9, label=label)
        for onset in s.onsets:
            ax.axvline(onset, color="k", lw=0.6, alpha=0.5)
        ax.set_title(f"({s.name}) {s.description.split(';')[0]}", fontsize=9)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("flange error [mm]")
    for ax in list(axes.flat)[len(scenarios):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
