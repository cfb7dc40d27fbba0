"""The moving-horizon estimator: the window loop over a record, and what it reports.

:class:`MovingHorizonEstimator` runs the window problem (:mod:`bwim.estimators.mhe.window`)
every ``step`` samples over the last ``W``, moving the exact arrival cost
(:mod:`bwim.estimators.mhe.arrival`) sample by sample between windows, and returns an
:class:`MHEResult`.  Nothing is built inside the loop: the window problem comes from its cache,
and each window only packs its parameters, solves and reads the solution back.

**Outputs.**  Each window finalises the loads of the samples that leave the horizon before the
next window (its first ``step`` samples; the last window all of its samples), so the reported
load of sample j has seen at least ``W - step`` samples after it.  Loads are NaN while an axle is
off the span.  Axle weights (Eq. 3.87, :func:`axle_weights`): with the static component, ``c`` of
the last window -- the time average of every load as estimated from all the samples (at the
optimum ``c`` is the mean of the loads it regularises; with the exact prior and no bounds it
equals DP+USC's weights to round-off); the average of the emitted, lagged loads is
``details["emitted_load_means_N"]``.  Plain Tikhonov has no ``c``: its weights are the average of
the emitted loads.  Why not the emitted loads for USC too: they are lagged estimates, early ones
made before most of the crossing was seen, and with bounds their average is biased upward
(negative excursions clipped, none of the positive ones); measured on a 5 kN front axle with 5 %
noise, clipping moved that average from -1 % to +27 % while ``c`` did not move.

*Weights within the load bounds.*  The bounds apply to what is reported.  At the window's
optimum the terms in ``c`` vanish: ``rho sum_j m_j (c - P_j)`` and the arrival cost's (``A``,
``b`` and, through the first state, ``Psi``), so ``c`` is the average of the window's bounded
loads pulled by the prior of the samples before -- and that prior is the unconstrained
filter's, whose past loads were never bounded.  ``c`` can therefore leave the bounds the loads
keep: on a sign-flipped record with ``nonnegative = true`` every load was >= 0 and ``c`` -57.7
and -28.8 kN; with ``load_cap = 1`` N every load was <= 1 N and ``c`` 57.7 and 28.8 kN.  With a
bound set, the weights are ``c`` (Tikhonov: the emitted loads' average) projected onto
``[lower, upper]``, the nearest weights the bounds admit, and ``details`` say which axles were
clipped (``weights_clipped_to_bounds``) and keep the unprojected ``c``
(``static_component_N``).  Where ``c`` lies within the bounds nothing changes: on the light
front axle of tests/test_mhe.py (30 kN, 5 % noise) ``nonnegative`` left ``c`` 0.9 % off while
the bounded emitted loads' average was 1.8 % off.  For Tikhonov the projection only removes
the solver's round-off (emitted averages of -4e-20 N measured with ``nonnegative``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
import time

import numpy as np

from bwim.estimate import SolveError
from bwim.estimators import settings as _settings
from bwim.estimators.mhe.arrival import ArrivalCost
from bwim.estimators.mhe.solvers import DEFAULT_SOLVER, check_formulation, check_solver, tuned_solver_options
from bwim.estimators.mhe.window import WindowQP, WindowStructure, window_qp
from bwim.estimators.options import freeze_options
from bwim.progress import report
from bwim.model.statespace import Stages
from bwim.threads import single_threaded_blas

REGULARIZATIONS = _settings.MHE_REGULARIZATIONS
"""``"usc"``: the static component c as a decision variable; ``"tikhonov"``: plain Eq. 3.73."""

DEFAULT_WINDOW_S = 0.5
"""Window length [s] when neither ``window=`` nor ``identification.window`` gives one (rounded
to samples, at least 10 and at most :data:`DEFAULT_WINDOW_MAX` samples).  With the exact arrival
cost the window only sets how many later samples an emitted load has seen (its lag); the weights
do not depend on it.  Measured at 10 m/s on ISO-B with 5 % noise (200 Hz), the rear axle's load
error (Eq. 3.86) was 21.8, 15.2, 10.8 and 9.5 % with W = 25, 50, 100, 200 samples against
DP+USC's 9.5 %."""

DEFAULT_WINDOW_MAX = 100
"""Cap of the default window [samples]: a window's cost grows faster than W (the condensed
window's response blocks ``Q F^m G_l`` grow as W^2)."""

DEFAULT_STEP_FRACTION = 5
"""Without ``step``, a window is solved every W / 5 samples (at least 1): at 200 Hz with the
default window, every 20 samples (0.1 s), so that an emitted load has seen at least 80 later
samples.  A record costs one window solve every ``step`` samples and one update of the prior a
sample, so a smaller step gives each emitted load more later samples at the price of more
window solves (scripts/compare_solvers_mhe.py measures both)."""


# ====================================================================== checks
def _check_window(window, N: int) -> int:
    """W in samples: an integer, 2 <= W <= N."""
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) and not (
            isinstance(window, float) and window.is_integer()):
        raise ValueError(f"identification.window must be an integer number of samples, got {window!r}")
    W = int(window)
    if W < 2:
        raise ValueError(f"identification.window must be at least 2 samples, got {W}")
    if W > N:
        raise ValueError(f"identification.window = {W} samples is longer than the record ({N} samples)")
    return W


def _check_step(step, W: int) -> int:
    """The step in samples: an integer, 1 <= step <= W."""
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) and not (
            isinstance(step, float) and step.is_integer()):
        raise ValueError(f"identification.mhe_step must be an integer number of samples, got {step!r}")
    s = int(step)
    if not 1 <= s <= W:
        raise ValueError(f"identification.mhe_step must be between 1 and the window ({W}) samples, got {s}")
    return s


def _check_bounds(lower, upper):
    """``(lower, upper)`` [N] as floats (None: unbounded), lower < upper."""
    try:
        lo = -np.inf if lower is None else float(lower)
        hi = np.inf if upper is None else float(upper)
    except (TypeError, ValueError):
        raise ValueError(f"identification.load_bounds must be numbers [N], got {lower!r}, {upper!r}") from None
    if math.isnan(lo) or math.isnan(hi) or lo >= hi or lo == np.inf or hi == -np.inf:
        raise ValueError(f"identification.load_bounds must satisfy lower < upper [N], got {lower!r}, {upper!r}")
    return lo, hi


def _samples(name: str, value, h: float, minimum: int) -> int:
    """A number of samples from an int, or from seconds given as a string like "0.25 s"."""
    if isinstance(value, str):
        v = value.strip().lower()
        if v.endswith("s"):
            try:
                sec = float(v[:-1])
            except ValueError:
                raise ValueError(f"identification.{name} must be samples or seconds like '0.25 s', "
                                 f"got {value!r}") from None
            if not (math.isfinite(sec) and sec > 0):
                raise ValueError(f"identification.{name} must be positive, got {value!r}")
            return max(minimum, int(round(sec / h)))
        raise ValueError(f"identification.{name} must be samples or seconds like '0.25 s', got {value!r}")
    return value


def window_and_step(window, step, h: float, N: int) -> tuple[int, int]:
    """W and the step in samples from the settings' ``window`` and ``step`` (samples, seconds as
    "0.25 s", or None for the defaults :data:`DEFAULT_WINDOW_S` and
    :data:`DEFAULT_STEP_FRACTION`), for a record of ``N`` samples ``h`` [s] apart."""
    if window is None:
        window = min(_samples("window", f"{DEFAULT_WINDOW_S} s", h, 10), DEFAULT_WINDOW_MAX, N)
    W = _check_window(_samples("window", window, h, 2), N)
    step = step if step is not None else max(1, W // DEFAULT_STEP_FRACTION)
    return W, _check_step(_samples("mhe_step", step, h, 1), W)


# ====================================================================== the estimator
@dataclass
class MHEResult:
    """What :meth:`MovingHorizonEstimator.run` returns (loads in N, moments in N m)."""

    loads: np.ndarray                 # (N, a), NaN for inactive axles
    fitted: np.ndarray                # (N, k)
    static_component: np.ndarray      # (a,) c of the last window [N]
    window_starts: np.ndarray
    statuses: list
    iterations: list
    solve_times: np.ndarray           # per window: the CasADi call [s]
    window_times: np.ndarray          # per window: prior update + data + solve [s]
    build_time: float
    cache_hit: bool
    structure: WindowStructure
    window_qp: "WindowQP"             # the window problem solved, built once per structure
    last_window_loads: np.ndarray     # (W, a) [N], the last window's whole solution
    info: dict = field(default_factory=dict)


class MovingHorizonEstimator:
    """Moving-horizon Method II on one record's :class:`~bwim.model.statespace.Stages`.

    Parameters
    ----------
    stages : Stages
        The discrete model over the record (time-varying G_j, D_j, active mask).
    rho : float
        Weight of ``||P_j - m_j c||^2`` [m^2] (:meth:`StateSpaceModel.load_penalty`).
    moment_scale : float
        g [m] (:attr:`StateSpaceModel.moment_scale`).
    window : int
        W, samples in the horizon (2 <= W <= N).
    step : int
        Samples between window solves (1 <= step <= W).
    regularization : "usc" or "tikhonov"
        Static component as a decision variable (default) or plain zeroth-order Tikhonov.
    arrival : bool
        Exact arrival cost (default).  False drops it: each window starts from the previous
        window's estimate of its first state, held fixed, and the static component forgets the
        samples before the window.
    lower, upper : float
        Bounds on the loads of the axles on the span [N] (default -inf, inf).
    rate_penalty : float
        mu' >= 0: weight of ``||P_j - P_{j-1}||^2`` relative to rho (``mu = rate_penalty rho``).
    solver : str
        One of :data:`SUPPORTED_SOLVERS` (others CasADi has may be tried, unsupported).
    formulation : "condensed" or "banded" (default per solver, :data:`DEFAULT_FORMULATION`).
    solver_overrides : dict
        Merged into :func:`tuned_solver_options`.
    load_scale : float
        p [N]: loads are divided by it inside the solver (default from the moments' size).
    """

    def __init__(self, stages: Stages, rho: float, moment_scale: float, window: int, step: int = 1,
                 regularization: str = "usc", arrival: bool = True, lower: float = -np.inf,
                 upper: float = np.inf, rate_penalty: float = 0.0, solver: str = DEFAULT_SOLVER,
                 formulation: str | None = None, solver_overrides: dict | None = None,
                 load_scale: float | None = None):
        N = stages.n_stages
        self.stages = stages
        self.window = _check_window(window, N)
        self.step = _check_step(step, self.window)
        if regularization not in REGULARIZATIONS:
            raise ValueError(f"identification.mhe_regularization must be one of {REGULARIZATIONS}, "
                             f"got {regularization!r}")
        self.static = regularization == "usc"
        if not (isinstance(rho, (int, float, np.floating)) and math.isfinite(rho) and rho > 0):
            raise ValueError(f"rho (the load penalty) must be a positive number, got {rho!r}")
        self.rho = float(rho)
        self.g = float(moment_scale)
        self.arrival = bool(arrival)
        self.lower, self.upper = _check_bounds(lower, upper)
        rp = float(rate_penalty)
        if not (math.isfinite(rp) and rp >= 0):
            raise ValueError(f"identification.rate_penalty must be a non-negative number, got {rate_penalty!r}")
        self.rate_penalty = rp
        self.solver = check_solver(solver)
        self.formulation = check_formulation(self.solver, formulation)
        self.options = tuned_solver_options(self.solver, solver_overrides)
        self.load_scale = load_scale
        F = stages.F
        rows, cols = np.nonzero(F)
        self.structure = WindowStructure(
            n_states=stages.n_states, n_axles=stages.n_axles, n_sensors=stages.n_outputs,
            window=self.window, f_pattern=(tuple(rows.tolist()), tuple(cols.tolist())),
            static=self.static, rate=rp > 0, formulation=self.formulation, solver=self.solver,
            options=freeze_options(self.options))
        self._f_values = F[rows, cols]

    def window_starts(self) -> np.ndarray:
        """First samples of the windows: 0, step, 2 step, ..., and N - W last."""
        N, W, s = self.stages.n_stages, self.window, self.step
        starts = list(range(0, N - W + 1, s))
        if starts[-1] != N - W:
            starts.append(N - W)
        return np.array(starts)

    def run(self, moments) -> MHEResult:
        """Estimate the loads of the record's moments (N, k) [N m] window by window.

        Raises
        ------
        SolveError
            A window's solver did not report success (window index, start time and status in
            the message).
        """
        st = self.stages
        z = np.asarray(moments, dtype=float)
        N, a, k, n = st.n_stages, st.n_axles, st.n_outputs, st.n_states
        if z.shape != (N, k):
            raise ValueError(f"moments must have shape {(N, k)}, got {z.shape}")
        if not np.all(np.isfinite(z)):
            raise ValueError("moments must be finite")
        qp, hit = window_qp(self.structure)
        W = self.window
        g = self.g
        ps = self.load_scale
        if ps is None:
            ps = max(float(np.max(np.abs(z))) / g, 1e-300)
        scale = g * ps
        zi = z / scale
        Qi = st.Q / g
        Di = st.D / g
        rho_i = self.rho / g**2
        mu_i = self.rate_penalty * rho_i
        lower = self.lower / ps
        upper = self.upper / ps
        prior = ArrivalCost(st.F, Qi, rho_i, a, self.static, F_blocks=getattr(st, "F_blocks", None))
        starts = self.window_starts()
        loads = np.full((N, a), np.nan)
        fitted = np.full((N, k), np.nan)
        final_int = np.zeros((N, a))
        statuses, iters = [], []
        solve_times = np.zeros(starts.size)
        window_times = np.zeros(starts.size)
        p = np.empty(qp.layout.size)
        active = st.active
        rate_mask = np.zeros((N, a), dtype=bool)
        rate_mask[1:] = active[1:] & active[:-1]
        zero_L = np.zeros((n, n))
        x_next = np.zeros(n)
        warm = None
        last_c = np.zeros(a)
        last_loads = None
        with single_threaded_blas():
            for w, s in enumerate(starts):
                t0 = time.perf_counter()
                nxt = starts[w + 1] if w + 1 < starts.size else N
                sl = slice(s, s + W)
                act_w = active[sl]
                if self.arrival:
                    xhat, L = prior.xhat, prior.L
                    A_eff, b_eff, Psi = prior.A, prior.b, prior.Psi
                else:
                    # no arrival cost: the first state is the previous window's estimate, held
                    # fixed (L = 0), and the static component has no memory of the past
                    xhat, L = x_next, zero_L
                    A_eff, b_eff, Psi = np.zeros((a, a)), np.zeros(a), np.zeros((n, a))
                kw = {}
                if self.static:
                    A_eff = A_eff.copy()
                    # an axle the data have not seen has an undetermined c: pin it (c = 0, it
                    # touches nothing else).  Seen = before the window or on the span at a sample
                    # before the window's last: the last sample's load reaches no moment of the
                    # window but through D_j, zero away from the sensors' elements, and an axle on
                    # the span there only made the window's Hessian exactly singular (qpOASES:
                    # "unboundedness", osqp: "dual infeasible").
                    seen = (prior.seen if self.arrival else np.zeros(a, bool)) | act_w[:-1].any(axis=0)
                    A_eff[np.diag_indices(a)] += np.where(seen, 0.0, 1.0)
                    kw.update(Psi=Psi, A=A_eff, b=b_eff)
                if self.rate_penalty > 0:
                    p_prev = final_int[s - 1] if s > 0 else np.zeros(a)
                    rm = rate_mask[sl].copy()
                    if s == 0:
                        rm[0] = False
                    kw.update(mu=mu_i, rate_mask=rm, p_prev=p_prev)
                qp.pack(self._f_values, Qi, zi[sl], st.G[sl], Di[sl], act_w, xhat, L, rho_i,
                        out=p, **kw)
                lbx, ubx = qp.bounds(act_w, lower, upper)
                x0 = lam_x0 = lam_g0 = None
                if warm is not None:
                    x0, lam_x0, lam_g0 = qp.warm_start(warm[1], int(s - warm[0]))
                sol = qp.solve(p, lbx, ubx, x0=x0, lam_x0=lam_x0, lam_g0=lam_g0)
                solve_times[w] = sol.solve_time
                statuses.append(sol.status)
                iters.append(sol.iterations)
                if not sol.success:
                    raise SolveError(f"MHE window {w} (samples {s}..{s + W - 1}, solver "
                                     f"{self.solver}, {self.formulation})", sol.status)
                warm = (s, sol)
                report(w + 1, starts.size, "MHE windows")
                # the first state and the finalised samples' states, loads and moments
                X = xhat + L @ sol.e
                if self.static:
                    X = X + Psi @ sol.c
                P_w = np.where(act_w, sol.loads, 0.0)
                last = nxt if w + 1 < starts.size else s + W
                final_int[s:last] = P_w[:last - s]
                moved = self.arrival and w + 1 < starts.size
                if moved:                # move the prior to the next window's first sample
                    prior.advance(zi[s:nxt], st.G[s:nxt], Di[s:nxt], active[s:nxt])
                if moved and prior.last_block is not None:
                    # the finalised samples' moments from the same block matrices:
                    # O_T X + Phi P (ArrivalCost.block_moments); the state is not needed further
                    fitted[s:nxt] = prior.block_moments(X, P_w[:nxt - s]) * scale
                else:
                    for j in range(s, last):
                        q = j - s
                        fitted[j] = (Qi @ X + Di[j] @ P_w[q]) * scale
                        X = st.F @ X + st.G[j] @ P_w[q]
                    x_next = X
                last_c = sol.c
                last_loads = P_w
                window_times[w] = time.perf_counter() - t0
        loads = np.where(active, final_int * ps, np.nan)
        last_window = np.where(active[N - W:], last_loads * ps, np.nan)
        return MHEResult(loads=loads, fitted=fitted, static_component=np.asarray(last_c) * ps,
                         window_starts=starts, statuses=statuses, iterations=iters,
                         solve_times=solve_times, window_times=window_times,
                         build_time=qp.build_time, cache_hit=hit, structure=self.structure, window_qp=qp,
                         last_window_loads=last_window, info={"load_scale_N": ps})


# ====================================================================== axle weights
def axle_weights(static_component, emitted_means, static: bool, lower: float = -np.inf,
                 upper: float = np.inf) -> tuple[np.ndarray, str, np.ndarray]:
    """Eq. 3.87's axle weights of a run, within the load bounds (module docstring "Outputs").

    Parameters
    ----------
    static_component : (a,) c of the last window [N] (:attr:`MHEResult.static_component`).
    emitted_means : (a,) each axle's emitted loads averaged over its samples on the span [N].
    static : True with the static component (USC), False for plain Tikhonov.
    lower, upper : the loads' bounds [N] (-inf, inf: none).

    Returns
    -------
    weights : (a,) [N]: ``c`` (USC) or the emitted loads' average (Tikhonov), projected onto
        ``[lower, upper]`` when a bound is set (unchanged without bounds).
    source : what the weights are, for the result's details.
    clipped : (a,) bool, the axles whose weight the projection moved.
    """
    weights = np.asarray(static_component if static else emitted_means, dtype=float)
    source = ("static component c of the last window (Eq. 3.87 of the whole-record estimate)" if static
              else "Eq. 3.87 of the emitted loads")
    if not (math.isfinite(lower) or math.isfinite(upper)):
        return weights, source, np.zeros(weights.shape, dtype=bool)
    kept = np.clip(weights, lower, upper)
    clipped = kept != weights
    bound = " <= ".join([f"{lower:g} N"] * math.isfinite(lower) + ["P"] + [f"{upper:g} N"] * math.isfinite(upper))
    moved = ", ".join(str(i + 1) for i in np.flatnonzero(clipped)) or "none"
    return kept, f"{source}, projected onto the load bounds {bound} (axles clipped: {moved})", clipped
