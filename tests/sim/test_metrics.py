"""The distance to the path (sim/metrics.path_distance) against the exact answer and brute force."""

import numpy as np

from warp_dmpc.sim.metrics import path_distance


def test_the_distance_to_the_path_is_exact_whenever_along_it():
    t = np.linspace(0.0, 2 * np.pi, 4000)
    eight = np.stack([np.cos(t), np.sin(2 * t) / 2, 0 * t], axis=1)
    rng = np.random.default_rng(0)
    # points 1 cm off the path (in the plane's normal), in any order: a lag costs nothing
    points = eight[rng.permutation(len(t))] + [0.0, 0.0, 0.01]
    np.testing.assert_allclose(path_distance(points, eight), 0.01, atol=1e-12)
    # scattered points: against every segment's exact distance
    points = eight[rng.integers(0, len(t), 300)] + rng.normal(0, 0.05, (300, 3))
    a, seg = eight[:-1], np.diff(eight, axis=0)
    rel = points[:, None] - a[None]
    s = np.clip(np.einsum("cij,ij->ci", rel, seg) / np.einsum("ij,ij->i", seg, seg), 0, 1)
    brute = np.sqrt(((rel - s[..., None] * seg) ** 2).sum(-1).min(axis=1))
    np.testing.assert_allclose(path_distance(points, eight), brute, atol=1e-12)
