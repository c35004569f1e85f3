"""The concurrent-planner benchmark runs each arrangement and counts what it promises (no timing
is asserted: the figures are the benchmark's to print, on whatever machine runs it)."""

import pytest

from warp_dmpc.jobs.bench import bench_control_concurrent


@pytest.mark.slow
def test_the_planner_replans_beside_the_inner_loop_in_a_thread_and_in_the_runtimes_process():
    rows = bench_control_concurrent("planar2", steps=300, replan_period=0.01)
    assert [r["mode"] for r in rows] == ["alone", "thread", "thread, switch 0.1 ms", "runtime: planner process"]
    assert rows[0]["replans"] == 0 and rows[0]["p99_vs_alone"] == 1.0
    for r in rows:
        assert r["steps"] == 290 and 0 < r["p50_us"] <= r["p99_us"] <= r["max_us"]
    for r in rows[1:]:  # the planner ran meanwhile: 0.3 s at 100 Hz, less what overran
        assert 5 <= r["replans"] <= 31 and 0 <= r["late_replans"] <= r["replans"] + 1
    assert rows[-1]["after_step_p99_us"] > 0 and rows[0]["after_step_p99_us"] == 0  # the hand-over, timed apart
