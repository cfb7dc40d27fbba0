"""``bwim explain``: the reported problem is the one the estimator solves."""
from __future__ import annotations

import dataclasses
import io
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pytest

import bwim
from bwim import cli
from bwim import explanation as explain  # the module (bwim.explain is its function)
from bwim.model.bridge import BridgeParameters
from bwim.estimators import static
from bwim.influence import closed_form_values
from bwim.record import Record
from factories import with_passage

ROOT = Path(__file__).resolve().parent.parent
P3 = bwim.load_problem(ROOT / "problems" / "static_3axle.toml")
P5_PATH = ROOT / "problems" / "static_5axle.toml"


def crossing_record(problem, weights, rate):
    """Moments of constant weights from the printed closed form (Eq. 3.56)."""
    (v,) = problem.passages
    t = v.entry_time + np.arange(-0.02, v.crossing_duration(problem.bridge.span) + 0.05, 1.0 / rate)
    x = problem.axle_positions(t)
    m = sum(w * closed_form_values(x[:, i], problem.bridge.span, problem.sensor_positions)
            for i, w in enumerate(weights))
    return Record(t=t, measured_moments=m, sensor_positions=np.asarray(problem.sensor_positions))


@pytest.mark.parametrize("solver, hess_nnz", [("ipopt", 6), ("sqpmethod", 9)])
def test_static_sizes_are_those_of_the_nlp_the_estimator_solves(solver, hess_nnz):
    rec = crossing_record(P3, [60e3, 95e3, 95e3], rate=173.0)     # a record length no test uses
    nt, k, n = rec.n_samples, 3, 3
    ex = explain.explain(P3, rec, "static", solver=solver)
    est = bwim.identify(P3, rec, method="static", solver=solver)
    # the estimator found the very solver explain built (same structure, from the cache)
    assert est.info["solver_cached"] is True
    assert static.build_solver(nt, k, n, solver)[0] is ex.solver_function
    assert ex.sizes() == {"y": n} == {"y": est.axle_weights.size}
    assert sum(p["size"] for p in ex.parameters) == nt * k + nt * k * n + k * k + 2
    assert ex.solver_function.size1_in("p") == nt * k + nt * k * n + k * k + 2
    jac = ex.pattern("Jacobian of the constraints g")
    hess = ex.pattern("Hessian of the Lagrangian")
    assert jac.shape == (0, n) and jac.nnz == 0
    assert hess.shape == (n, n) and hess.nnz == hess_nnz           # dense: upper triangle or full
    np.testing.assert_allclose(est.axle_weights, [60e3, 95e3, 95e3], rtol=1e-6)


def test_cli_names_every_block_with_its_size_and_plots(tmp_path):
    buf = io.StringIO()
    with redirect_stdout(buf):
        code = cli.main(["explain", str(ROOT / "problems" / "static_3axle.toml"), "--plot",
                         "--out", str(tmp_path)])
    text = buf.getvalue()
    assert code == 0
    rec = bwim.simulate(P3)
    nt = rec.n_samples
    assert "Decision variables (3 in all)" in text
    for name, size in [("y", 3), ("Z", nt * 3), ("A", nt * 9), ("B", 9), ("g", 0), ("bounds", 3)]:
        assert any(line.split()[:2] == [name, str(size)] for line in text.splitlines()), name
    assert "Sparsity of Hessian of the Lagrangian: 3 x 3, 6 nonzeros" in text
    assert "ipopt.hessian_constant = 'yes'" in text
    assert (tmp_path / "sparsity_static.png").stat().st_size > 1000


def test_geometry_only_problem_is_sized_on_its_crossing():
    p5 = bwim.load_problem(P5_PATH)
    ex = explain.explain(p5, method="static")
    t0, t1 = p5.time_on_bridge
    nt = int(np.ceil((t1 - t0) * p5.measurement.sampling_rate)) + 1
    assert ex.sizes() == {"y": 5}
    assert ex.parameters[0]["size"] == nt * 3
    assert "time grid" in ex.record


@pytest.mark.parametrize("method, modes", [("dp-usc", 0), ("dp", 4)])
def test_dp_sizes_are_those_the_dp_solves(method, modes):
    from bwim.estimators import dp

    small = dataclasses.replace(
        with_passage(P3, forces=None),
        bridge=BridgeParameters(span=30.0, flexural_rigidity=1.274916e11, mass_per_length=12000.0,
                                damping_ratio=0.02, elements=8))
    rec = crossing_record(small, [60e3, 95e3, 95e3], rate=60.0)
    ex = explain.explain(small, rec, method, regularization=1e-3, modes=modes)
    est = bwim.identify(small, rec, method=method, regularization=1e-3, modes=modes)
    n_states = est.info["n_states"]
    assert n_states == (2 * (2 * 9 - 2) if modes == 0 else 2 * modes)  # [R; R']: 9 nodes x 2 DOFs, 2 supports
    assert ex.sizes() == {"P": int(np.isfinite(est.loads).sum()), "X": rec.n_samples * n_states}
    stages = ex.stages
    phi = dp.stacked_system(stages)                                    # the dense reference
    pat = ex.pattern("condensed system Phi (Z = Phi P)")
    assert pat.shape == phi.shape
    assert 0.97 * pat.nnz <= np.count_nonzero(phi) <= pat.nnz
    jac = ex.pattern("Jacobian of the dynamics constraints")
    assert jac.shape == (rec.n_samples * n_states, rec.n_samples * n_states + phi.shape[1])


def test_mhe_explanation_names_the_blocks_of_the_window_problem_it_solved():
    rec = crossing_record(P3, [60e3, 95e3, 95e3], rate=100.0)
    W = 30
    ex = explain.explain(P3, rec, "mhe", regularization=1e-2, window=W)
    # sizes from the problem alone: 3 axles, 3 sensors, all FE DOFs of 30 elements with 2 supports
    # in modal coordinates (n = 2 n_dof states); osqp's condensed window: variables [c; P]
    a, k = P3.n_axles, len(P3.sensor_positions)
    n = 2 * (2 * (P3.bridge.elements + 1) - 2)
    assert (a, k, n) == (3, 3, 120)
    assert ex.sizes() == {"c": a, "P": a * W}
    params = {p["name"]: p["size"] for p in ex.parameters}
    assert {q: params[q] for q in ("Q", "z", "G", "D", "m", "xhat", "L", "rho", "Psi", "A", "b")} == {
        "Q": k * n, "z": k * W, "G": n * W * a, "D": k * W * a, "m": a * W, "xhat": n, "L": n * n,
        "rho": 1, "Psi": n * a, "A": a * a, "b": a}
    assert 0 < params["F"] <= 2 * n                       # modal F: four diagonal blocks
    assert {o["name"]: o["size"] for o in ex.objective} == {"misfit": W * k, "penalty": W * a, "arrival": n}
    hess = ex.pattern("Hessian H")
    assert hess.shape == (a + a * W, a + a * W)
    assert ex.pattern("constraint matrix A").shape == (0, a + a * W)
    qp = ex.window_solver                  # the estimator's own window problem (its cache)
    assert qp.solver.is_a("Conic") and qp.solver.sparsity_in("h").shape == hess.shape


def test_pattern_text_marks_the_nonzeros():
    p = explain.Pattern("m", (3, 4), 3, rows=np.array([0, 1, 2]), cols=np.array([0, 1, 3]))
    assert p.text() == "    *...\n    .*..\n    ...*"
