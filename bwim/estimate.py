"""The result every estimator returns, and the error a failed solve raises."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class SolveError(RuntimeError):
    """A solver did not succeed; ``status`` is the solver's own return status."""

    def __init__(self, message: str, status: str):
        super().__init__(f"{message} (solver status: {status})")
        self.status = status


@dataclass(frozen=True)
class Estimate:
    """Identified axle weights (and loads, for Method II) with the solver's report.

    Attributes
    ----------
    method : "static", "dp", "dp-usc", "mhe", ...
    axle_weights : (n_axles,) static axle weights N_i [N], front first (Method I: the NLP's
        solution; Method II: the time average of the loads, Eq. 3.87).
    solver, solver_status, iterations, time_s : what solved it, its status, its iterations and
        the wall time of the solve [s].
    t : (n_t,) times of ``loads`` and ``fitted_moments`` [s].
    loads : (n_t, n_axles) identified time-varying axle loads [N] at the times ``t`` (Method II),
        NaN while an axle is off the span; None for Method I.
    interval_loads : (n_t, n_axles) the unknowns Method II solves for: P_j, the load held over
        [t_j, t_{j+1}) (:mod:`bwim.model.statespace`); ``loads`` is
        :func:`bwim.model.statespace.loads_at_samples` of them.  Bounds apply to these.
    fitted_moments : (n_t, k) the model's moments at the estimate [N m].
    info : method-specific extras (lambda, USC iterations, ...).
    """

    method: str
    axle_weights: np.ndarray
    solver: str
    solver_status: str
    iterations: int
    time_s: float
    t: np.ndarray | None = None
    loads: np.ndarray | None = None
    fitted_moments: np.ndarray | None = None
    info: dict = field(default_factory=dict)
    interval_loads: np.ndarray | None = None

    @property
    def gross_weight(self) -> float:
        """N_g = sum of the axle weights [N] (Eq. 3.87)."""
        return float(np.sum(self.axle_weights))
