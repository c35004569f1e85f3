"""The distance to the path (sim/metrics.path_distance, path_rms_mm) against the exact answer and brute force."""

import numpy as np
import pytest

from warp_dmpc.sim.metrics import path_distance, path_rms_mm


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


def test_the_path_rms_leaves_out_where_the_reference_crosses_a_limit_along_the_path():
    """A flange 1 cm off the path around where the reference crosses a limit, 1 mm off elsewhere, and late
    (it is where the reference was 0.5 s before): the RMS from the path where no limit binds is 1 mm,
    found by the path's own samples, not by the time."""
    dt = 1e-3
    t = np.arange(0.0, 4.0, dt)
    ref = np.stack([np.cos(t), np.sin(t), 0 * t], axis=1)  # a circle, 1 rad/s
    beyond = (t > 1.5) & (t < 2.0)
    lag = int(0.5 / dt)
    at = np.clip(np.arange(len(t)) - lag, 0, None)  # the reference sample the flange is at
    off = np.where(beyond[at] | (np.convolve(beyond, np.ones(2 * 290 + 1), "same") > 0)[at], 0.01, 0.001)
    record = {"t": t, "flange_ref": ref, "flange_pos": ref[at] + off[:, None] * [0.0, 0.0, 1.0]}
    assert path_rms_mm(record, beyond) == pytest.approx(1.0, abs=1e-9)
    assert path_rms_mm(record) > 3.0  # every step: the 1 cm stretch counts
