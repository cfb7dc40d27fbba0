"""Checks the latent-force-model tests share: the smoother against the dense Gaussian posterior of
the same prior, and a likelihood graph's gradient against central differences."""
from __future__ import annotations

import numpy as np
import scipy.linalg

from bwim.estimators import dp as D
from bwim.estimators.lfm import smoother as KS
from bwim.estimators.lfm.augmented import log_likelihood_physical


def assert_smoother_is_the_dense_posterior(am, st, z, Cd, ax, weight_std, noise):
    """The Kalman smoother of the augmented model ``am`` on moments ``z`` equals, to 1e-8, the dense
    posterior of ``Z = Phi P + e``, ``P = w + d``: ``Cov d = Cd`` over the active cells (``ax`` their
    axles), the weights' prior ``weight_std`` [N], each sensor's ``noise`` [N m]: means, standard
    deviations and the log-likelihood.  Returns ``(Phi, B, mean)`` for further checks."""
    f = KS.kalman_filter(am.A, am.C, am.Qp, am.R, z / am.moment_unit, am.x0, am.P0)
    xs, Ps = KS.smoother(am.A, am.C, f)
    loads = np.einsum("jan,jn->ja", am.load_rows, xs)[st.active] * am.load_scale
    var = np.einsum("jan,jnm,jam->ja", am.load_rows, Ps, am.load_rows)[st.active] * am.load_scale**2
    Phi = D.stacked_system(st)
    B = (ax[:, None] == np.arange(st.active.shape[1])[None, :]).astype(float)
    C = weight_std**2 * B @ B.T + Cd
    S = Phi @ C @ Phi.T + np.diag(np.tile(noise**2, st.n_stages))
    cho = scipy.linalg.cho_factor(S)
    zz = z.reshape(-1)
    mean = C @ Phi.T @ scipy.linalg.cho_solve(cho, zz)
    cov = C - C @ Phi.T @ scipy.linalg.cho_solve(cho, Phi @ C)
    ll = -0.5 * (zz @ scipy.linalg.cho_solve(cho, zz) + 2 * np.log(np.diag(cho[0])).sum() + zz.size * np.log(2 * np.pi))
    assert np.abs(loads - mean).max() <= 1e-8 * np.abs(mean).max()
    assert np.abs(np.sqrt(var) - np.sqrt(np.diag(cov))).max() <= 1e-8 * np.sqrt(np.diag(cov)).max()
    assert abs(log_likelihood_physical(f.loglik, am, z.size) - ll) <= 1e-8 * abs(ll)
    return Phi, B, mean


def assert_gradient_is_central_differences(graph, theta, p, step: float = 1e-5):
    """``graph.gradient`` at ``theta`` equals central differences of ``graph.loglik`` (1e-6 of its largest)."""
    grad = np.asarray(graph.gradient(theta, p)).ravel()
    fd = np.array([(float(graph.loglik(theta + d, p)) - float(graph.loglik(theta - d, p))) / (2 * step)
                   for d in np.eye(theta.size) * step])
    assert np.abs(grad - fd).max() <= 1e-6 * np.abs(grad).max()


def small_two_forces():
    """The two-moving-forces benchmark coarsened for the LFM tests (6 elements, 100 Hz) with its
    4-mode model: ``(problem, record, h, model, stages)``."""
    import tomllib
    from pathlib import Path

    import bwim
    from bwim.model.statespace import model_for_problem, record_stages
    from bwim.problem import problem_from_dict

    two = Path(__file__).resolve().parent.parent / "problems" / "two_moving_forces.toml"
    data = tomllib.loads(two.read_text())
    data["bridge"]["elements"] = 6
    data["measurement"]["sampling_rate"] = 100.0
    problem = problem_from_dict(data, source=two)
    rec = bwim.simulate(problem)
    h = rec.t[1] - rec.t[0]
    model = model_for_problem(problem, h, modes=4)
    return problem, rec, h, model, record_stages(problem, rec, model)
