"""Method II as moving-horizon estimation (MHE): time-varying axle loads from a stream.

Chapter section 3.4.2 (Eqs. 3.60-3.88) with the discrete model and time indexing of
:mod:`bwim.model.statespace`: ``X_{j+1} = F X_j + G_j P_j``, ``Z_hat_j = Q X_j + D_j P_j`` (moments
[N m], loads [N], the model's scaled state), ``P_j`` the loads of sample j, the bridge at rest at
the first sample.  DP+USC (:mod:`bwim.estimators.dp`) needs the whole record; the MHE answers as
the samples arrive, can bound the loads, and keeps up with the sampling rate.

Every ``step`` samples a window problem over the last ``W`` samples -- the misfit (Eq. 3.76) and
the load penalty about the static component (Eq. 3.74) with the exact arrival cost of the samples
before -- gives the loads of the samples leaving the horizon.  The parts:

* :mod:`~bwim.estimators.mhe.window`: the window QP, its structure (the cache key) and parameter
  layout, its condensed and banded formulations (:class:`WindowQP`, :class:`CondensedWindow`,
  :class:`BandedWindow`), the condensed window's linear solve (:class:`DirectWindow`, the default
  solver ``direct``) and the cache of built problems (:func:`window_qp`);
* :mod:`~bwim.estimators.mhe.arrival`: the arrival cost, a square-root Kalman filter
  (:class:`ArrivalCost`, advanced a step of samples at a time), with its derivation;
* :mod:`~bwim.estimators.mhe.solvers`: the supported QP solvers, their tuned options
  (:func:`tuned_solver_options`), how each is called and its status;
* :mod:`~bwim.estimators.mhe.estimator`: the window loop (:class:`MovingHorizonEstimator`,
  :class:`MHEResult`) and the reported weights (Eq. 3.87, within the load bounds);
* here: :func:`identify_mhe`, a problem and a record in, an :class:`~bwim.estimate.Estimate` out.

A window whose solver does not report success raises :class:`~bwim.estimate.SolveError`, naming
the window, its samples and the solver's status.
"""
from __future__ import annotations

from dataclasses import replace
import math
import time

import numpy as np

from bwim.estimate import Estimate, HorizonReport, SolverReport
from bwim.estimators.dp import axle_means, select_lambda
from bwim.estimators.method_two import record_model
from bwim.estimators.mhe.arrival import ArrivalCost
from bwim.estimators.mhe.estimator import (DEFAULT_STEP_FRACTION, DEFAULT_WINDOW_MAX, DEFAULT_WINDOW_S,
                                           REGULARIZATIONS, MHEResult, MovingHorizonEstimator,
                                           axle_weights, window_and_step)
from bwim.estimators.mhe.solvers import (DEFAULT_FORMULATION, DEFAULT_SOLVER, FORMULATIONS, HPIPM_INF,
                                         SOLVER_FORMULATIONS, SUPPORTED_SOLVERS, check_solver,
                                         tuned_solver_options)
from bwim.estimators.mhe.window import (QP_CACHE, BandedWindow, CondensedWindow, DirectWindow, WindowQP,
                                        WindowSolution, WindowStructure, window_qp)
from bwim.estimators.settings import MHESettings, resolve
from bwim.model.statespace import loads_at_samples, uniform_record

_SOLVER_FORMULATIONS = SOLVER_FORMULATIONS     # the name scripts and tests have used

__all__ = ["ArrivalCost", "BandedWindow", "CondensedWindow", "DirectWindow", "DEFAULT_FORMULATION", "DEFAULT_SOLVER",
           "DEFAULT_STEP_FRACTION", "DEFAULT_WINDOW_MAX", "DEFAULT_WINDOW_S", "FORMULATIONS",
           "HPIPM_INF", "MHEResult", "MovingHorizonEstimator", "QP_CACHE", "REGULARIZATIONS",
           "SOLVER_FORMULATIONS", "SUPPORTED_SOLVERS", "WindowQP", "WindowSolution",
           "WindowStructure", "identify_mhe", "tuned_solver_options", "window_qp"]


def identify_mhe(problem, record, settings: MHESettings | None = None, **options) -> Estimate:
    """Identify time-varying axle loads by moving-horizon estimation (module docstring).

    The settings (:class:`~bwim.estimators.settings.MHESettings`) are ``settings``, else the
    problem's ``[identification]`` table's, with ``options`` (field names) in place of their
    values (:func:`bwim.estimators.settings.settings_for`).

    Parameters
    ----------
    problem : Problem
        Bridge, sensors and axle geometry (positions ``x_i(t)`` from the problem).
    record : Record
        ``t`` [s] (uniform) and ``measured_moments`` (N, k) [N m].
    settings : MHESettings, optional
        Default: the problem's.  The fields, also as ``options``:
    regularization : float, "gcv" or "lcurve"
        Dimensionless lambda, the same semantics as DP (``rho = lambda k g^2``).  "gcv" and
        "lcurve" choose it as DP does, by :func:`bwim.estimators.dp.evaluate_lambda` over the lambda
        grid on the whole record (USC fixed point for ``mhe_regularization = "usc"``): an offline
        calibration, not part of the streaming cost (its time is ``lambda_selection_time_s``).
    window : int or str
        W, samples in the horizon, or seconds as "0.25 s" (default :data:`DEFAULT_WINDOW_S`,
        at most :data:`DEFAULT_WINDOW_MAX` samples).  The cost grows with the window's samples
        and the model's states: at high sampling rates on the full model a truncated model
        (``modes=10``) or a longer step keeps the estimator up with the samples.
    solver : str
        :data:`SUPPORTED_SOLVERS`; default ``identification.mhe_solver`` or :data:`DEFAULT_SOLVER`.
        (``identification.solver`` is Method I's and is not used here.)
    step : int or str
        Samples (or seconds) between window solves (default W / :data:`DEFAULT_STEP_FRACTION`).
    modes : int
        Modes of the state-space model (0: all FE DOFs in modal coordinates, as DP's default).
    mhe_regularization : "usc" (default) or "tikhonov".
    arrival_cost : bool
        Exact arrival cost (default True).
    nonnegative : bool
        Bound the loads on the span below by 0 (default False: DP's problem exactly).
    load_cap : float
        Upper bound of each load on the span [N] (default none).
    rate_penalty : float
        Weight of ``||P_j - P_{j-1}||^2`` relative to the load penalty (default 0: none).
    formulation : "condensed" or "banded" (default :data:`DEFAULT_FORMULATION`).
    solver_options : dict
        Merged into the tuned solver options (:func:`tuned_solver_options`).

    Returns
    -------
    Estimate
        ``method="mhe"``, ``loads`` (N, a) [N] (NaN off the span), ``axle_weights`` [N] by
        Eq. 3.87 (with USC: ``c`` of the last window; within the load bounds when one is set:
        :mod:`bwim.estimators.mhe.estimator`, "Outputs"),
        ``fitted_moments`` [N m], ``solver_status`` ("solved" when every window succeeded),
        ``horizon`` (:class:`~bwim.estimate.HorizonReport`: the window, the step, each window's
        status in the solver's words, its solve time (the CasADi call: QP data and solve) and
        iterations (-1 where the solver does not say; ``iterations`` then counts window
        solves), the real-time factor (processing time of all windows / record duration; the
        one-time build is ``build_time_s``) and the structure of the window problem),
        ``lambda_selection``, and ``details`` with ``solver``, ``formulation``,
        ``static_component_N``, ``emitted_load_means_N``, ``weights_from`` and, with a load
        bound, ``weights_clipped_to_bounds``, ...

    Raises
    ------
    ValueError
        Bad settings or record, before anything is built or solved.
    SolveError
        A window's solver failed.
    """
    t_start = time.perf_counter()
    settings = resolve("mhe", problem, settings, options)
    solver = check_solver(settings.solver)                  # available in this CasADi build
    formulation = settings.formulation_used
    mhe_regularization = settings.mhe_regularization
    lower = 0.0 if settings.nonnegative else -np.inf
    upper = np.inf if settings.load_cap is None else settings.load_cap

    t, z, h = uniform_record(problem, record)
    N = t.size
    W, s = window_and_step(settings.window, settings.step, h, N)

    rm = record_model(problem, record, settings, samples=(t, z, h))
    model, stages = rm.model, rm.stages
    details = rm.info(settings)
    usc = mhe_regularization == "usc"
    selection = select_lambda(model, stages, z, settings, usc_fixed_point=usc)
    if selection.rule != "given":
        selection = replace(selection, note="DP's, on the whole record")
    lam = selection.chosen
    rho = model.load_penalty(lam)

    est = MovingHorizonEstimator(stages, rho, model.moment_scale, W, step=s,
                                 regularization=mhe_regularization, arrival=settings.arrival_cost,
                                 lower=lower, upper=upper, rate_penalty=settings.rate_penalty,
                                 solver=solver, formulation=formulation,
                                 solver_overrides=settings.solver_options)
    res = est.run(z)
    emitted = axle_means(np.where(stages.active, res.loads, 0.0), stages.active)
    # Eq. 3.87: USC's static component is the time average of the loads as estimated from every
    # sample (the fixed-point property c = mean P); the average of the emitted, lagged loads is
    # in the details.  Plain Tikhonov has no c: the emitted loads' average.  Either within the
    # load bounds (estimator module docstring, "Weights within the load bounds").
    weights, weights_from, clipped = axle_weights(res.static_component, emitted, usc, lower, upper)
    horizon = HorizonReport(
        window=W, window_s=W * h, step=s, starts=tuple(int(v) for v in res.window_starts),
        statuses=tuple(res.statuses), iterations=tuple(int(i) for i in res.iterations),
        solve_times_s=tuple(res.solve_times.tolist()), window_times_s=tuple(res.window_times.tolist()),
        record_duration_s=N * h, build_time_s=res.build_time, build_cached=res.cache_hit,
        structure=res.structure)
    details.update({
        "rho_m2": float(rho), "mhe_regularization": mhe_regularization,
        "solver": solver, "formulation": formulation, "arrival_cost": bool(settings.arrival_cost),
        "load_bounds_N": [None if not math.isfinite(lower) else lower,
                          None if not math.isfinite(upper) else upper],
        "rate_penalty": float(settings.rate_penalty),
        "static_component_N": res.static_component.tolist(),
        "weights_from": weights_from,
        "emitted_load_means_N": emitted.tolist(),
        "samples_on_span": stages.active.sum(axis=0).tolist(),
        "load_scale_N": res.info["load_scale_N"],
    })
    if math.isfinite(lower) or math.isfinite(upper):
        details["weights_clipped_to_bounds"] = clipped.tolist()     # which weights sit at a bound
    its = horizon.iterations
    report = SolverReport(name=solver, status="solved", success=True,
                          iterations=int(np.sum(its)) if horizon.iterations_known else len(its),
                          time_s=float(np.sum(res.solve_times)))
    return Estimate(method="mhe", axle_weights=weights, solver_report=report,
                    time_s=time.perf_counter() - t_start, t=t,
                    loads=loads_at_samples(res.loads, stages.active), interval_loads=res.loads,
                    fitted_moments=res.fitted, lambda_selection=selection, horizon=horizon,
                    details=details)
