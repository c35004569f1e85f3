"""How a dataset's episodes are split for training and validation: one rule for f_hat, V_hat and
the robustness constants, so each is validated on the episodes the others never saw."""

from __future__ import annotations

from warp_dmpc.core.config import ConfigError


def split_episodes(dataset, fraction: float) -> tuple[list[int], list[int]]:
    """(training, validation) episode indices: the last `fraction` of the done episodes of every
    scenario (at least one of each scenario that has two or more) are held out, so validation
    sees every scenario's disturbance; a dataset whose scenarios have one episode each falls back
    to the last `fraction` of all (at least one, and one left to train on)."""
    eps = dataset.done_episodes()
    if len(eps) < 2:
        raise ConfigError(f"{dataset.url}: training needs at least 2 done episodes (one held out), has {len(eps)}")
    by_scenario: dict[str, list[int]] = {}
    for i in eps:
        by_scenario.setdefault(dataset.scenarios[i], []).append(i)
    held = []
    for group in by_scenario.values():
        if len(group) >= 2:
            held += group[-min(max(1, int(round(fraction * len(group)))), len(group) - 1):]
    if not held:
        n_out = min(max(1, int(round(fraction * len(eps)))), len(eps) - 1)
        held = eps[-n_out:]
    held = sorted(held)
    return [i for i in eps if i not in held], held
