"""The result every estimator returns, its typed parts, and the error a failed solve raises.

An :class:`Estimate` holds the weights (and loads) and what produced them in typed, frozen parts:
the :class:`SolverReport` (every method), the :class:`LambdaSelection` (Method II), the
:class:`USCReport` (DP+USC) and the :class:`HorizonReport` (MHE); what is left method-specific is a
small ``details`` dict of plain values.  No solver, cache or other live object is part of a result.
:meth:`Estimate.to_dict` is what ``bwim identify`` writes as ``summary.json``; its ``warnings`` are
the result flags of :mod:`bwim.trust`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import json
import math
from pathlib import Path
from types import MappingProxyType

import numpy as np


class SolveError(RuntimeError):
    """A solver did not succeed; ``status`` is the solver's own return status."""

    def __init__(self, message: str, status: str):
        super().__init__(f"{message} (solver status: {status})")
        self.status = status


@dataclass(frozen=True)
class SolverReport:
    """What solved the problem and how it went.

    Attributes
    ----------
    name : the solver ("ipopt", "sqpmethod", "dp-riccati", "osqp", ...).
    status : its status in its own words ("Solve_Succeeded", "converged", "solved", ...).
    success : the status normalised: True when the solver reports success (an estimate is only
        returned then; a failure raises :class:`SolveError`).
    iterations : the solver's iterations (MHE: over all windows, or the window solves when the
        solver does not report its iterations; DP: 1, DP+USC: USC's iterations).
    time_s : wall time of the solve(s) [s] (MHE: the window solves).
    """

    name: str
    status: str
    success: bool
    iterations: int
    time_s: float


@dataclass(frozen=True)
class LambdaSelection:
    """How Method II's lambda was chosen (:func:`bwim.estimators.dp.select_lambda`).

    Attributes
    ----------
    rule : "given", "gcv" (the minimum of GCV over the grid) or "lcurve" (the L-curve's corner).
    chosen : the lambda used (dimensionless, :meth:`~bwim.model.statespace.StateSpaceModel.load_penalty`).
    grid : the lambdas evaluated (empty for "given").
    gcv : GCV at each lambda of the grid.
    residual_norms : ||Z - Z_hat|| at each lambda [N m].
    solution_norms : ||P|| (DP+USC: ||(I - Pi) P||) at each lambda [N].
    traces : tr A, the influence matrix's trace, at each lambda.
    time_s : wall time of the selection [s].
    note : where the rule was applied, when not on the estimator's own problem (the MHE: "DP's,
        on the whole record").
    """

    rule: str
    chosen: float
    grid: tuple = ()
    gcv: tuple = ()
    residual_norms: tuple = ()
    solution_norms: tuple = ()
    traces: tuple = ()
    time_s: float = 0.0
    note: str = ""

    def to_dict(self) -> dict:
        """summary.json's lambda keys (``lambda_selection``, ``lambda_grid``, ``gcv``, ...)."""
        out = {"lambda_selection": self.rule + (f" ({self.note})" if self.note else "")}
        if self.rule != "given":
            out.update({"lambda_grid": list(self.grid), "gcv": list(self.gcv),
                        "residual_norms_Nm": list(self.residual_norms),
                        "solution_norms_N": list(self.solution_norms),
                        "influence_traces": list(self.traces)})
        out.update({"lambda_selection_time_s": self.time_s, "lambda": self.chosen})
        return out


@dataclass(frozen=True)
class USCReport:
    """The updated static component's iteration (Figure 3.7).

    Attributes
    ----------
    iterations : iterations of steps 3-8.
    delta : the last ||P_k - P_(k-1)|| / ||P_k||.
    converged : delta below the tolerance.
    tolerance : step 8's tolerance.
    acceleration : "anderson" or "none".
    deltas : delta at each iteration.
    """

    iterations: int
    delta: float
    converged: bool
    tolerance: float
    acceleration: str
    deltas: tuple = field(default=(), repr=False)

    def to_dict(self) -> dict:
        return {"usc_iterations": self.iterations, "usc_delta": self.delta,
                "usc_converged": self.converged, "usc_tolerance": self.tolerance,
                "usc_acceleration": self.acceleration}


@dataclass(frozen=True)
class HorizonReport:
    """The moving-horizon estimator's windows (:mod:`bwim.estimators.mhe`).

    Attributes
    ----------
    window : W, samples in the horizon.  window_s : W h [s].
    step : samples between window solves.
    starts : first sample of each window.
    statuses : the solver's status of each window, in its own words.
    iterations : the solver's iterations of each window (-1 where it does not say).
    solve_times_s : each window's CasADi call, QP data and solve [s].
    window_times_s : each window's processing: prior update, data and solve [s].
    record_duration_s : N h [s].
    build_time_s : building the window problem [s] (0 from the cache).  build_cached : it was.
    structure : what the window problem was built for (:class:`bwim.estimators.mhe.WindowStructure`,
        a frozen value); :func:`bwim.estimators.mhe.window_qp` gives the built problem for it.
    """

    window: int
    window_s: float
    step: int
    starts: tuple
    statuses: tuple
    iterations: tuple
    solve_times_s: tuple = field(repr=False)
    window_times_s: tuple = field(repr=False)
    record_duration_s: float
    build_time_s: float
    build_cached: bool
    structure: object = field(default=None, repr=False, compare=False)

    @property
    def count(self) -> int:
        """Windows solved."""
        return len(self.starts)

    @property
    def status_counts(self) -> dict:
        """{status: windows}."""
        counts = {}
        for s in self.statuses:
            counts[s] = counts.get(s, 0) + 1
        return counts

    @property
    def processing_time_s(self) -> float:
        """All windows' processing [s] (the one-time build is ``build_time_s``)."""
        return float(np.sum(self.window_times_s))

    @property
    def real_time_factor(self) -> float:
        """Processing time of all windows / record duration."""
        return self.processing_time_s / self.record_duration_s

    @property
    def iterations_known(self) -> bool:
        """The solver reported its iterations for every window."""
        return all(i >= 0 for i in self.iterations)

    def to_dict(self) -> dict:
        return {"window": self.window, "window_s": self.window_s, "step": self.step, "windows": self.count,
                "window_statuses": list(self.statuses), "window_status_counts": self.status_counts,
                "window_solve_time_median_s": float(np.median(self.solve_times_s)),
                "window_solve_time_max_s": float(np.max(self.solve_times_s)),
                "window_time_median_s": float(np.median(self.window_times_s)),
                "processing_time_s": self.processing_time_s, "record_duration_s": self.record_duration_s,
                "real_time_factor": self.real_time_factor,
                "build_time_s": self.build_time_s, "build_cached": self.build_cached,
                "window_solve_times_s": list(self.solve_times_s),
                "window_iterations": list(self.iterations),
                "iterations_counted": ("solver iterations over all windows" if self.iterations_known else
                                       "window solves (the solver does not report its iterations)")}


SUMMARY_KEYS = ("method", "solver", "solver_status", "solver_success", "iterations", "time_s",
                "axle_weights_N", "gross_weight_N", "warnings")
"""The keys :meth:`Estimate.to_dict` begins with."""


@dataclass(frozen=True, repr=False)
class Estimate:
    """Identified axle weights (and loads, for Method II) with the report of what produced them.

    Attributes
    ----------
    method : "static", "dp", "dp-usc" or "mhe".
    axle_weights : (n_axles,) static axle weights N_i [N], front first (Method I: the NLP's
        solution; Method II: the time average of the loads, Eq. 3.87).
    solver_report : :class:`SolverReport`; ``solver``, ``solver_status``, ``iterations`` are its
        name, status and iterations.
    time_s : wall time of the identification [s] (Method I: of the solve).
    t : (n_t,) times of ``loads`` and ``fitted_moments`` [s].
    loads : (n_t, n_axles) identified time-varying axle loads [N] at the times ``t`` (Method II),
        NaN while an axle is off the span; None for Method I.
    fitted_moments : (n_t, k) the model's moments at the estimate [N m].
    interval_loads : (n_t, n_axles) the unknowns Method II solves for: P_j, the load held over
        [t_j, t_{j+1}) (:mod:`bwim.model.statespace`); ``loads`` is
        :func:`bwim.model.statespace.loads_at_samples` of them.  Bounds apply to these.
    lambda_selection : :class:`LambdaSelection` (Method II), else None.
    usc : :class:`USCReport` (DP+USC), else None.
    horizon : :class:`HorizonReport` (MHE), else None.
    load_std : (n_t, n_axles) posterior standard deviation of ``loads`` [N] (the latent force
        model, ``lfm``), else None.
    details : the method-specific rest, plain values (Method I: the objective, the active bounds,
        the weights' error correlation, ...; Method II: the model's size, rho, ...).
    warnings : what the record says against the result (:class:`bwim.trust.ResultWarning`: a code
        and a message each), set by :func:`bwim.identify`; empty when nothing is wrong.
    """

    method: str
    axle_weights: np.ndarray
    solver_report: SolverReport
    time_s: float
    t: np.ndarray | None = None
    loads: np.ndarray | None = None
    fitted_moments: np.ndarray | None = None
    interval_loads: np.ndarray | None = None
    lambda_selection: LambdaSelection | None = None
    usc: USCReport | None = None
    horizon: HorizonReport | None = None
    details: dict = field(default_factory=dict)
    load_std: np.ndarray | None = None
    warnings: tuple = ()

    @property
    def flagged(self) -> bool:
        """The result has warnings (:attr:`warnings`)."""
        return bool(self.warnings)

    @property
    def solver(self) -> str:
        return self.solver_report.name

    @property
    def solver_status(self) -> str:
        return self.solver_report.status

    @property
    def iterations(self) -> int:
        return self.solver_report.iterations

    @property
    def gross_weight(self) -> float:
        """N_g = sum of the axle weights [N] (Eq. 3.87)."""
        return float(np.sum(self.axle_weights))

    @property
    def info(self):
        """Everything but the core, flat and read only, under summary.json's keys: ``details``,
        then the lambda selection, USC and horizon reports (:meth:`to_dict` is its JSON form)."""
        out = dict(self.details)
        for part in (self.lambda_selection, self.usc, self.horizon):
            if part is not None:
                out.update(part.to_dict())
        return MappingProxyType(out)

    def to_dict(self) -> dict:
        """summary.json's content: :data:`SUMMARY_KEYS`, then every JSON-serialisable entry of
        :attr:`info` (arrays as lists, non-finite numbers as null)."""
        out = {"method": self.method, "solver": self.solver, "solver_status": self.solver_status,
               "solver_success": bool(self.solver_report.success), "iterations": int(self.iterations),
               "time_s": float(self.time_s),
               "axle_weights_N": np.asarray(self.axle_weights, dtype=float).tolist(),
               "gross_weight_N": self.gross_weight,
               "warnings": [w.to_dict() for w in self.warnings]}
        for key, value in self.info.items():
            if key in out:
                continue
            try:
                out[str(key)] = jsonable(value)
            except (TypeError, ValueError):
                pass  # not serialisable: left out of the summary
        return out

    def __repr__(self) -> str:
        weights = ", ".join(f"{w / 1e3:.2f}" for w in np.asarray(self.axle_weights, dtype=float))
        return (f"Estimate({self.method}: axle weights [{weights}] kN, gross {self.gross_weight / 1e3:.2f} kN, "
                f"{self.solver} {self.solver_status}"
                + (f"; flagged: {', '.join(w.code for w in self.warnings)}" if self.warnings else "") + ")")


def jsonable(value):
    """``value`` as plain JSON types (arrays as lists, non-finite floats as None), or raise TypeError."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    elif isinstance(value, np.generic):
        value = value.item()
    elif isinstance(value, Path):
        value = str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (dict, MappingProxyType)):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    json.dumps(value, allow_nan=False)
    return value
