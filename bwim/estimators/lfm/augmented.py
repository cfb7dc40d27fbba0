"""The bridge's state-space model with each axle load as states: static weight + dynamic prior.

The bridge of :mod:`bwim.model.statespace` (``X_{j+1} = F X_j + G_j P_j``,
``Z_j = Q X_j + D_j P_j``, ``P_j`` the load held over ``[t_j, t_{j+1})``, Eqs. 3.64-3.68, 3.75)
with the load of axle i written as (a latent force model; Alvarez et al. 2009, Hartikainen and
Sarkka 2010)::

    P_j[i] = w_i + H_i d_{i,j},      w_i constant (its static weight, a diffuse prior),
    d_{i,j+1} = Ad_i d_{i,j} + e_{i,j},   e ~ N(0, Qd_i)   (:mod:`bwim.estimators.lfm.kernels`)

(or, with a coupled prior, :class:`~bwim.estimators.lfm.kernels.CoupledPrior`, the same layout with
the axles' ``d_i`` correlated: ``Qd`` and ``P_inf`` full over the axles' states), so the augmented
state ``x = [X; w; d_1; ...; d_a]`` evolves as::

    x_{j+1} = A_j x_j + noise,   A_j = [[F, G_j Hl], [0, blkdiag(I_a, Ad_1, ..., Ad_a)]]
    Z_j     = C_j x_j + v_j,     C_j = [Q, D_j Hl],   v_j ~ N(0, diag(sigma_s^2))

with ``Hl`` the (a, n_l) map from the load states to the loads.  The load's prior is discretised
exactly (Van Loan) and enters the bridge held over the interval, as in DP: the discretisation of
the bridge is DP's, so the two methods estimate the same ``P_j``.  ``X_0 = 0`` (the bridge at
rest), ``w ~ N(0, s_w^2 I)`` with ``s_w`` far above any weight (a diffuse prior), ``d_0 ~ N(0,
P_inf)`` (the stationary prior: the load's dynamics started long before the record).

**Internal units.**  Loads are divided by a load scale ``L0`` [N] and moments by ``g L0`` (g the
model's moment scale [m]), so the state, the noise and the prior are all of order one; the
log-likelihood is reported in the physical units (``- N k log(g L0)``).
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from bwim.estimators.lfm.kernels import CoupledPrior, DelayedPrior, LoadPrior
from bwim.model.statespace import Stages


@dataclass(frozen=True)
class AugmentedModel:
    """The augmented linear-Gaussian model over one record, in internal units (see module).

    Attributes
    ----------
    A : (N, n, n) transitions x_j -> x_{j+1}.  C : (N, k, n) outputs.  Qp : (n, n) process noise.
    R : (k,) measurement noise variances.  x0 : (n,) prior mean.  P0 : (n, n) prior covariance.
    load_rows : (N, a, n) row i maps x_j to the load of axle i (zero rows for inactive axles).
    weight_index : (a,) indices of the static weights in x.
    active : (N, a).  n_bridge : bridge states.  load_scale : L0 [N].  moment_unit : g L0 [N m].
    """

    A: np.ndarray
    C: np.ndarray
    Qp: np.ndarray
    R: np.ndarray
    x0: np.ndarray
    P0: np.ndarray
    load_rows: np.ndarray
    weight_index: np.ndarray
    active: np.ndarray
    n_bridge: int
    load_scale: float
    moment_unit: float

    @property
    def n_states(self) -> int:
        return int(self.A.shape[1])

    def blocks(self) -> dict:
        """The sizes of the state's blocks (for ``bwim explain``)."""
        a = self.weight_index.size
        return {"bridge": self.n_bridge, "static weights": a,
                "dynamic load states": self.n_states - self.n_bridge - a}


def load_map(priors) -> np.ndarray:
    """Hl (a, n_l): the loads from the load states [w_1..w_a, d_1, .., d_a]."""
    a = len(priors)
    n_l = a + sum(p.n_states for p in priors)
    Hl = np.zeros((a, n_l))
    i0 = a
    for i, p in enumerate(priors):
        Hl[i, i] = 1.0
        _, _, _, H = p.continuous()
        Hl[i, i0:i0 + p.n_states] = H
        i0 += p.n_states
    return Hl


def augmented_model(stages: Stages, h: float, priors, noise_std, weight_prior_std: float,
                    moment_scale: float, load_scale: float) -> AugmentedModel:
    """Build the :class:`AugmentedModel` (module docstring).

    Parameters
    ----------
    stages : the bridge's stages over the record (:func:`bwim.model.statespace.record_stages`).
    h : sample interval [s].
    priors : one :class:`~bwim.estimators.lfm.kernels.LoadPrior` an axle (sigma in N), or one
        :class:`~bwim.estimators.lfm.kernels.CoupledPrior` or
        :class:`~bwim.estimators.lfm.kernels.DelayedPrior` of all axles (gains in N).
    noise_std : (k,) each sensor's noise standard deviation [N m].
    weight_prior_std : s_w [N], the static weights' prior standard deviation (diffuse).
    moment_scale : g [m].  load_scale : L0 [N].
    """
    N, a, k, nb = stages.n_stages, stages.n_axles, stages.n_outputs, stages.n_states
    L0, g = float(load_scale), float(moment_scale)
    coupled = isinstance(priors, (CoupledPrior, DelayedPrior))     # one prior of all axles
    if (priors.n_axles if coupled else len(priors)) != a:
        raise ValueError(f"augmented_model: one load prior an axle ({a}), got "
                         f"{priors.n_axles if coupled else len(priors)}")
    if coupled:
        scaled = priors.scaled(L0)
        Hd = scaled.load_map()
        Hl = np.zeros((a, a + Hd.shape[1]))
        Hl[:, :a] = np.eye(a)
        Hl[:, a:] = Hd
    else:
        scaled = [LoadPrior(p.kinds, tuple(tuple(v / L0 if name == "sigma_n" else v for v, name in
                                                 zip(par, _names(kind))) for kind, par in zip(p.kinds, p.params)))
                  for p in priors]
        Hl = load_map(scaled)
    n_l = Hl.shape[1]
    n = nb + n_l
    Al = np.eye(n_l)
    Ql = np.zeros((n_l, n_l))
    Pl = np.zeros((n_l, n_l))
    Pl[:a, :a] = (weight_prior_std / L0) ** 2 * np.eye(a)
    i0 = a
    for p in ([scaled] if coupled else scaled):
        Ad, Qd, Pinf, _ = p.discrete(h)
        m = p.n_states
        Al[i0:i0 + m, i0:i0 + m] = Ad
        Ql[i0:i0 + m, i0:i0 + m] = Qd
        Pl[i0:i0 + m, i0:i0 + m] = Pinf
        i0 += m
    A = np.zeros((N, n, n))
    A[:, :nb, :nb] = stages.F
    A[:, :nb, nb:] = stages.G @ Hl            # (N, nb, a) @ (a, n_l)
    A[:, nb:, nb:] = Al
    C = np.zeros((N, k, n))
    C[:, :, :nb] = stages.Q / g
    C[:, :, nb:] = (stages.D / g) @ Hl
    Qp = np.zeros((n, n))
    Qp[nb:, nb:] = Ql
    P0 = np.zeros((n, n))
    P0[nb:, nb:] = Pl
    rows = np.zeros((N, a, n))
    rows[:, :, nb:] = np.where(stages.active[:, :, None], Hl[None], 0.0)
    noise = np.broadcast_to(np.asarray(noise_std, dtype=float), (k,))
    R = (noise / (g * L0)) ** 2
    return AugmentedModel(A=A, C=C, Qp=Qp, R=R, x0=np.zeros(n), P0=P0, load_rows=rows,
                          weight_index=nb + np.arange(a), active=stages.active.copy(), n_bridge=nb,
                          load_scale=L0, moment_unit=g * L0)


def _names(kind):
    from bwim.estimators.lfm.kernels import PARAMETERS

    return PARAMETERS[kind]


def log_likelihood_physical(loglik_internal: float, model: AugmentedModel, n_values: int) -> float:
    """The log-likelihood of the moments in N m from the internal one (Jacobian of the scaling)."""
    return float(loglik_internal - n_values * math.log(model.moment_unit))
