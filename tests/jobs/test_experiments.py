"""Metrics against hand-made cases, and the experiments end to end on short runs."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from warp_dmpc.cli import app
from warp_dmpc.sim.metrics import recovery_times, tracking_metrics

runner = CliRunner()


def test_recovery_times_on_a_made_up_error():
    t = np.arange(0, 10, 0.01)
    error = np.full_like(t, 1e-3)
    error[(t >= 2) & (t < 2.4)] = 5e-3  # back under 2 mm 0.4 s after the onset at 2 s
    error[t >= 7] = 5e-3  # never back after the onset at 7 s
    assert recovery_times(t, error, [2.0, 5.0, 7.0]) == pytest.approx([0.4, 0.0, float("inf")])


def test_tracking_metrics_of_a_constant_offset():
    t = np.arange(0, 4, 0.001)
    ref = np.zeros((len(t), 3))
    pos = ref + np.array([3e-3, 0, 4e-3])  # 5 mm everywhere
    tau = np.zeros((len(t), 2))
    tau[: len(t) // 2, 1] = 50.0
    m = tracking_metrics({"t": t, "flange_pos": pos, "flange_ref": ref, "tau": tau}, [1.0], torque_limit=[50.0, 50.0])
    assert m["rms_mm"] == pytest.approx(5.0) and m["max_mm"] == pytest.approx(5.0) and m["final_rms_mm"] == pytest.approx(5.0)
    assert m["recovery_s"] == [float("inf")] and m["saturation"] == pytest.approx(0.5)


SHORT = """
[[scenario]]
name = "push"
duration = 2.0
path = { kind = "circle", plane = "xz", radius = 0.1, period = 2.0 }
disturbances = [ { link = "forearm_link", profile = "step", force = [0, 0, -40], start = 0.8 } ]
"""


@pytest.mark.slow
def test_adaptive_experiment_writes_its_table_and_figure(tmp_path):
    scenarios = tmp_path / "push.toml"
    scenarios.write_text(SHORT)
    out = tmp_path / "run"
    result = runner.invoke(app, ["experiment", "adaptive", "--scenarios", str(scenarios), "--out", str(out)])
    assert result.exit_code == 0, result.output
    rows = {r["controller"]: r for r in json.loads((out / "results.json").read_text())["rows"]}
    assert rows["adaptive"]["final_rms_mm"] < 0.2 * rows["nominal"]["final_rms_mm"]
    assert (out / "tracking_error.png").stat().st_size > 10_000 and "| push | adaptive |" in (out / "results.md").read_text()


@pytest.mark.slow
def test_gradient_and_full_mode_experiments(tmp_path):
    result = runner.invoke(app, ["experiment", "gradients", "--duration", "0.5", "--hidden-layers", "6",
                                 "--out", str(tmp_path / "g")])
    assert result.exit_code == 0, result.output
    rows = json.loads((tmp_path / "g" / "gradients.json").read_text())["rows"]
    assert [r["law"] for r in rows][-1] == "sign" and all(len(r["median_grad_norm_per_layer"]) == 7 for r in rows)
    result = runner.invoke(app, ["experiment", "full-mode", "--robots", "planar2", "--out", str(tmp_path / "f")])
    assert result.exit_code == 0, result.output
    modes = {r["mode"]: r for r in json.loads((tmp_path / "f" / "full_mode.json").read_text())["rows"]}
    assert modes["full"]["final_rms_mm"] < 0.2 * modes["no adaptation"]["final_rms_mm"]


def test_experiment_bad_input(tmp_path):
    result = runner.invoke(app, ["experiment", "adaptive", "--law", "newton", "--out", str(tmp_path / "x")])
    assert result.exit_code == 2 and "update.law: unknown 'newton'" in result.output
    result = runner.invoke(app, ["experiment", "gradients", "--duration", "0", "--out", str(tmp_path / "y")])
    assert result.exit_code == 2 and "duration: must be positive" in result.output


@pytest.mark.slow
def test_sign_law_learns_where_the_plain_gradient_vanishes_or_explodes(tmp_path):
    """The paper's claim for the sign law, from `experiment gradients` at its default size (UR5e,
    scenario a for 4 s, the 40 N forearm force from 2 s; f_hat of 6 hidden layers of 32; the same
    initial weights for every law). Measured, seed 0 (seeds 1 and 2 in brackets):
    - the plain gradient at rate 1e-2: the per-layer gradient norms spread over nearly three decades,
      the first layer's median 1.6e-3 (1.2e-3, 2.5e-3) of the output layer's; it learns next to
      nothing: final-window RMS 11.94 mm (11.95, 11.90), against 12.47 mm without adaptation;
    - at rates 1e4 and 1e6: the first hidden layers' gradients vanish (medians exactly 0: tanh
      saturated), the last layers' explode (the output's median 1.9e9 at 1e4; at 1e6 the last
      hidden layer's 3.1e20 and the output's 2.2e8; largest 2.2e9 to 4.1e21); the arm is thrown
      off, 727-1190 mm;
    - the sign law, from the same weights: 0.0185 mm (0.0189, 0.0193), at most 1.51 mm (1.48, 1.56),
      its largest gradient norm 4.9e-3 (4.8e-3, 4.9e-3).
    The plain gradient does work in a window of rates: at 1e2, 0.0159 mm (0.0159, 0.0160), as the
    sign law does; the claim is that the sign law needs no such window. Bounds: 1.5x the worst
    seed for the sign law and the working rate, 2x for the layer spread; the failures with margins
    of 15% (11.9 mm against 10) to decades."""
    from warp_dmpc.jobs.experiments import gradient_flow

    result = gradient_flow(out=tmp_path / "g")
    rows = {r["law"]: r for r in result["rows"]}
    assert list(rows) == ["gradient 0.01", "gradient 100", "gradient 10000", "gradient 1e+06", "sign"]
    assert all(not r["diverged"] and r["held_steps"] == 0 for r in rows.values())
    sign, small = rows["sign"], rows["gradient 0.01"]
    # vanishing across the layers at the small rate, and no learning
    assert 3e-4 < small["first_to_last_layer_ratio"] < 5e-3
    assert small["final_rms_mm"] > 10.0 and small["final_rms_mm"] > 300 * sign["final_rms_mm"]
    # exploding at the large rates: hidden layers dead, the output layer's gradient huge, the arm lost
    for law in ("gradient 10000", "gradient 1e+06"):
        norms = np.array(rows[law]["median_grad_norm_per_layer"])
        assert norms[-1] > 1e8 and np.all(norms[:-2] == 0.0), (law, norms)
        assert rows[law]["max_grad_norm"] > 1e9 and rows[law]["final_rms_mm"] > 500.0, law
    # the sign law tracks from the same weights, at its default rate (none tuned to the gradients)
    assert sign["final_rms_mm"] < 0.03 and sign["max_mm"] < 2.5, sign
    assert 0 < sign["median_grad_norm_per_layer"][0] and sign["max_grad_norm"] < 1e-2  # they stay small
    # ... as the plain gradient does only at a rate in its window
    assert rows["gradient 100"]["final_rms_mm"] < 0.024
    for name in ("gradients.json", "gradients.md", "gradient_flow.png"):
        assert (tmp_path / "g" / name).exists(), name


@pytest.mark.slow
def test_value_ablations_short_horizon_and_sparse_cost(tmp_path):
    """`experiment value` at half its rounds (2 rounds of Algorithm 1, 200 fit steps; planar2,
    scenario a, six held-out episodes of 40 replans), the README's V_hat claims that hold on every
    seed measured. Measured, seed 0 (the test's), and the worst of seeds 1-3 in brackets:
    - V_hat stands in for the horizon it cuts: at N = 5 the mean joint error goes from 0.0610 to
      0.0364 rad, against 0.0378 at N = 10 without V_hat; it closes 106% (71%) of the N = 5 to
      N = 10 gap, and ends 0.96x (1.06x) N = 10's error;
    - with the sparse cost V_hat is what steers: 0.207 to 0.124 rad, 0.60x (0.60x: seed 0 is the worst);
    - without V_hat, N = 10 beats N = 5: 0.62x (0.83x);
    - what does not hold (README): at N = 10, V_hat costs: 1.13x (1.09-1.12x) the error without it.
    Not asserted: "the Sobolev term is needed" holds on seed 0 (4 rounds: 0.090 vs 0.045 rad) and
    seed 2 (1.35x), not on seed 1 (4 rounds: 0.0265 vs 0.0260). Bounds: the worst seed's figure
    with a margin of 8-17%."""
    from warp_dmpc.jobs.experiments import value_ablations
    from warp_dmpc.nets.value import ValueConfig

    variants = {"N=5": (5, ValueConfig()), "N=10": (10, ValueConfig()),
                "N=10, sparse cost": (10, ValueConfig(cost="sparse"))}
    result = value_ablations(out=tmp_path / "v", rounds=2, variants=variants)
    rows = {r["variant"]: r for r in result["rows"]}
    assert list(rows) == list(variants) and [r["horizon"] for r in rows.values()] == [5, 10, 10]
    short, longer, sparse = rows["N=5"], rows["N=10"], rows["N=10, sparse cost"]
    closed = (short["error_without_value_rad"] - short["error_with_value_rad"]) / (
        short["error_without_value_rad"] - longer["error_without_value_rad"])
    assert closed > 0.6, (short, longer)
    assert short["error_with_value_rad"] < 1.15 * longer["error_without_value_rad"], (short, longer)
    assert short["error_with_value_rad"] < 0.95 * short["error_without_value_rad"], short  # 0.60x (0.88x)
    assert sparse["error_with_value_rad"] < 0.7 * sparse["error_without_value_rad"], sparse
    assert longer["error_without_value_rad"] < 0.9 * short["error_without_value_rad"]
    assert 1.0 < longer["error_with_value_rad"] / longer["error_without_value_rad"] < 1.3, longer
    for name in ("value_ablations.json", "value_ablations.md", "value_ablations.png"):
        assert (tmp_path / "v" / name).exists(), name
