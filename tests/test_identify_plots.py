"""``bwim identify --plot``: fit, identified against true loads, the L-curve / GCV curve."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bwim import cli
from bwim.estimate import Estimate
from bwim.plots import lambda_curve, plot_estimate_extras

ROOT = Path(__file__).resolve().parent.parent

SMALL = """
[bridge]
span = 30.0
flexural_rigidity = 1.274916e11
mass_per_length = 12000.0
damping_ratio = 0.02
elements = 8

[vehicle]
speed = 25.0
[[forces]]
offset = 0.0
static = 60.0e3
harmonics = [{ amplitude = 5.0e3, frequency = 2.0, phase = 0.0 }]
[[forces]]
offset = 4.0
static = 90.0e3

[sensors]
positions = [7.5, 15.0, 22.5]

[measurement]
sampling_rate = 60.0
noise_level = 0.01
noise_seed = 3
"""


def simulate(tmp_path):
    problem = tmp_path / "small.toml"
    problem.write_text(SMALL)
    out = tmp_path / "sim"
    assert cli.main(["simulate", str(problem), "--out", str(out)]) == 0
    return problem, out


def test_static_plot_has_the_fit_and_no_loads(tmp_path):
    problem, sim = simulate(tmp_path)
    out = tmp_path / "id"
    assert cli.main(["identify", str(problem), "--measurements", str(sim / "measurements.csv"),
                     "--truth", str(sim / "truth.csv"), "--plot", "--out", str(out)]) == 0
    assert (out / "fit.png").exists()
    assert not (out / "loads.png").exists() and not (out / "lcurve.png").exists()


@pytest.mark.parametrize("lam, curve", [("lcurve", "lcurve.png"), ("gcv", "gcv.png")])
def test_dp_plots_loads_against_truth_and_the_lambda_curve(tmp_path, lam, curve):
    problem, sim = simulate(tmp_path)
    out = tmp_path / "id"
    assert cli.main(["identify", str(problem), "--measurements", str(sim / "measurements.csv"),
                     "--truth", str(sim / "truth.csv"), "--method", "dp-usc", "--lambda", lam,
                     "--modes", "6", "--plot", "--out", str(out)]) == 0
    for name in ("fit.png", "loads.png", curve):
        assert (out / name).stat().st_size > 1000, name
    other = {"lcurve.png": "gcv.png", "gcv.png": "lcurve.png"}[curve]
    assert not (out / other).exists()


def test_an_lcurve_table_in_info_is_plotted(tmp_path):
    # the data contract with the estimators: info["lcurve"] = {lambda, residual_norm, solution_norm}
    lam = np.logspace(-4, 2, 13)
    res, sol = 1e3 * (1 + lam), 1e5 / (1 + 10 * lam)
    est = Estimate(method="mhe", axle_weights=np.array([1.0, 2.0]), solver="x", solver_status="ok",
                   iterations=1, time_s=0.0,
                   info={"lcurve": {"lambda": lam, "residual_norm": res, "solution_norm": sol},
                         "lambda_selection": "lcurve", "lambda": lam[6]})
    curve = lambda_curve(est.info)
    np.testing.assert_array_equal(curve["lambda"], lam)
    assert curve["chosen"] == lam[6]
    paths = plot_estimate_extras(tmp_path, est)
    assert paths == [tmp_path / "lcurve.png"] and paths[0].stat().st_size > 1000
    assert lambda_curve({"lambda": 1.0}) is None
