"""``bwim identify --plot``: fit, identified against true loads, the L-curve / GCV curve."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import bwim
from bwim import cli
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


def test_the_lcurve_an_estimator_chose_on_is_the_one_plotted(tmp_path):
    # the real path: DP+USC's own lambda selection, against the L-curve recomputed point by point
    from bwim.estimators import dp as D
    from bwim.estimators.method_two import record_model
    from bwim.estimators.settings import settings_for

    path, sim = simulate(tmp_path)
    problem = bwim.load_problem(path)
    record = bwim.read_measurements(sim / "measurements.csv", problem)
    grid = np.logspace(-5, 1, 7)
    est = D.identify_dp(problem, record, usc=True, regularization="lcurve", lambda_grid=grid, modes=6)
    settings = settings_for("dp-usc", problem, modes=6)
    rm = record_model(problem, record, settings)
    points = [D.evaluate_lambda(rm.model, rm.stages, rm.z, lam, usc_fixed_point=True) for lam in grid]
    residual = [p.residual_norm for p in points]
    solution = [p.solution_norm for p in points]
    curve = lambda_curve(est.lambda_selection)
    np.testing.assert_array_equal(curve["lambda"], grid)
    # the grid's numbers come from the Gram factorisation: the DP's point by point to ~1e-11
    np.testing.assert_allclose(curve["residual"], residual, rtol=1e-10)
    np.testing.assert_allclose(curve["solution"], solution, rtol=1e-10)
    assert curve["selection"] == "lcurve"
    assert curve["chosen"] == D.lcurve_corner(grid, residual, solution)[0] == est.info["lambda"]
    paths = plot_estimate_extras(tmp_path, est)
    assert tmp_path / "lcurve.png" in paths and (tmp_path / "lcurve.png").stat().st_size > 1000
    assert not (tmp_path / "gcv.png").exists()
    fixed = D.identify_dp(problem, record, usc=True, regularization=1e-3, modes=6)
    assert lambda_curve(fixed.lambda_selection) is None      # a given lambda has no curve


def test_mhe_with_gcv_plots_the_gcv_curve(tmp_path):
    # the MHE chooses lambda as DP does (on the whole record): its GCV curve is plotted too
    problem, sim = simulate(tmp_path)
    out = tmp_path / "id"
    assert cli.main(["identify", str(problem), "--measurements", str(sim / "measurements.csv"),
                     "--truth", str(sim / "truth.csv"), "--method", "mhe", "--lambda", "gcv",
                     "--modes", "6", "--plot", "--out", str(out)]) == 0
    for name in ("fit.png", "loads.png", "gcv.png"):
        assert (out / name).stat().st_size > 1000, name
    assert not (out / "lcurve.png").exists()
