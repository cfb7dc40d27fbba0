"""The warm forward path and the MHE's direct window reuse what does not change, with the same numbers.

Each cached or restructured piece is checked against an independent computation: the vehicle's
frequencies against SciPy's generalised eigenproblem, the crossing's cached start against the
CasADi functions called directly, the window's Phi against the scatter of
:class:`CondensedWindow`'s triplets, and the window's row-block products against the dense ones.
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

import bwim
import bwim.cache
from bwim.estimators import mhe as M
from bwim.model import interaction

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_mhe import _packed_window  # noqa: E402


def reference():
    return bwim.load_problem(ROOT / "problems" / "reference.toml")


def test_vehicle_frequencies_are_cached_by_parameters_and_equal_the_generalised_eigenproblem():
    vehicle = reference().passages[0].vehicle
    m, _, k, kt, _, _ = vehicle.numeric_matrices()
    k = k.copy()
    for dof, kti in zip(vehicle.axle_dofs, kt):
        k[dof, dof] += kti
    truth = np.sqrt(np.sort(np.abs(scipy.linalg.eigvalsh(k, m)))) / (2 * np.pi)
    cache = bwim.cache.get("vehicle_frequencies")
    first = interaction.vehicle_frequencies(vehicle)
    before = cache.info()
    again = interaction.vehicle_frequencies(vehicle)
    assert cache.info().hits == before.hits + 1 and cache.info().misses == before.misses
    np.testing.assert_allclose(first, truth, rtol=1e-12)
    again[0] = -1.0                                    # a copy: the cached value cannot change
    assert np.array_equal(interaction.vehicle_frequencies(vehicle), first)
    stiffer = dataclasses.replace(vehicle, tyre_stiffness=tuple(2 * v for v in vehicle.tyre_stiffness))
    interaction.vehicle_frequencies(stiffer)
    assert cache.info().misses == before.misses + 1
    assert not np.allclose(interaction.vehicle_frequencies(stiffer), first)


def test_the_cached_start_of_a_crossing_equals_the_casadi_functions_and_depends_on_the_positions():
    problem = reference()
    grid = interaction.crossing_grid(problem, interaction.beam_for(problem.bridge))
    graph = interaction.crossing_graph(problem, grid)
    inputs = interaction.crossing_inputs(problem, grid)
    args = (inputs.p, inputs.X[:, 0], inputs.road[:, 0], inputs.speed)
    consts, *first = graph.start(*args)
    direct = graph.constants(inputs.p)
    assert np.array_equal(consts, np.asarray(direct))
    for got, want in zip(first, graph.initial(direct, *args[1:])):
        assert np.array_equal(got, np.asarray(want))
    assert not consts.flags.writeable
    cache = bwim.cache.get("crossing_start")
    hits = cache.info().hits
    assert graph.start(*args)[0] is consts and cache.info().hits == hits + 1
    misses = cache.info().misses
    on_span = graph.start(inputs.p, inputs.X[:, 0] + 10.0, inputs.road[:, 0], inputs.speed)
    assert cache.info().misses == misses + 1
    assert not np.array_equal(on_span[1], first[0])            # the bridge takes the loads on the span


@pytest.mark.parametrize("static", [True, False], ids=["usc", "tikhonov"])
def test_the_direct_windows_phi_equals_the_scatter_of_the_condensed_triplets(static):
    qp, p = _packed_window(static)
    lay = qp.layout

    def block(name):
        lo, hi, shape = lay.blocks[name]
        return p[lo:hi].reshape(shape, order="F")

    O = qp._observability(block("F"), block("Q"))
    M_ = O @ block("G")
    D = block("D")
    rr, cc, src = qp._phi_index
    scatter = np.zeros((qp.W * qp.k, qp.W * qp.a))
    scatter[rr, cc] = np.concatenate([M_.ravel(order="F"), D.ravel(order="F")])[src]
    out = np.full(scatter.shape, np.nan, order="F")
    np.testing.assert_allclose(qp._phi(O, block("G"), D, out=out), scatter, rtol=0,
                               atol=1e-13 * np.abs(scatter).max())


@pytest.mark.parametrize("static", [True, False], ids=["usc", "tikhonov"])
def test_the_direct_windows_sample_blocks_give_the_dense_products(static, monkeypatch):
    qp, p = _packed_window(static)
    H, g, _ = qp.numeric_data(p)
    monkeypatch.setattr(qp, "SAMPLE_BLOCKS", 1)
    monkeypatch.setattr(qp, "_blocks", None)
    assert len(qp._sample_blocks) == 1
    H1, g1, _ = qp.numeric_data(p)
    monkeypatch.setattr(qp, "_blocks", None)       # the cached window problem keeps its blocks
    np.testing.assert_allclose(H, H1, rtol=0, atol=1e-12 * np.abs(H1).max())
    np.testing.assert_allclose(g, g1, rtol=0, atol=1e-12 * np.abs(g1).max())
    assert np.array_equal(H, H.T)


def test_the_arrival_costs_block_moments_equal_the_state_recursion():
    """ArrivalCost.block_moments after an advance: the T samples' moments Q X_j + D_j P_j with
    X_{j+1} = F X_j + G_j P_j, stepped sample by sample."""
    from test_mhe import small_record

    _, rec, model, st, _ = small_record()
    g = model.moment_scale
    z = rec.measured_moments / g / 1e5
    prior = M.ArrivalCost(st.F, st.Q / g, model.load_penalty(1e-2) / g**2, st.n_axles, True,
                          F_blocks=st.F_blocks)
    s, T = 30, 20
    prior.advance(z[:s], st.G[:s], st.D[:s] / g, st.active[:s])
    prior.advance(z[s:s + T], st.G[s:s + T], st.D[s:s + T] / g, st.active[s:s + T])
    rng = np.random.default_rng(3)
    X = rng.standard_normal(st.n_states)
    loads = rng.standard_normal((T, st.n_axles))
    got = prior.block_moments(X, loads)
    P = np.where(st.active[s:s + T], loads, 0.0)
    want = []
    for q in range(T):
        want.append(st.Q / g @ X + st.D[s + q] / g @ P[q])
        X = st.F @ X + st.G[s + q] @ P[q]
    want = np.array(want)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())
    prior.step(z[s + T], st.G[s + T], st.D[s + T] / g, st.active[s + T])
    assert prior.last_block is None                  # a step leaves no block to read
