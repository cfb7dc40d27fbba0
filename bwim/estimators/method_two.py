"""What Method II's estimators share: their settings and the record's model (DP, DP+USC, MHE).

:func:`bwim.estimators.dp.identify_dp` and :func:`bwim.estimators.mhe.identify_mhe` read the same
keys of ``[identification]`` (a keyword argument overrides the problem's value) and build the
same discrete model over a record (:mod:`bwim.model.statespace`); both are here once, so the two
estimators cannot drift apart in what a setting means.

Settings (all validated before anything is built or solved):

* ``regularization``: the dimensionless lambda (:meth:`StateSpaceModel.load_penalty`), or
  "gcv" / "lcurve" to choose it over ``lambda_grid`` (default :data:`DEFAULT_LAMBDA_GRID`);
* ``modes``: 0 for all FE DOFs, m for the first m modes;
* ``static_correction``: modal model, static flexibility of the discarded modes in D_j;
* ``load_position``: "midpoint" (default) or "start", where the load held over
  [t_j, t_{j+1}) acts (:func:`bwim.model.statespace.record_stages`);
* ``coordinates``: "modal" (default) or "nodal" for ``modes = 0``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
import time

import numpy as np

from bwim.model.statespace import (LOAD_POSITIONS, Stages, StateSpaceModel, model_for_problem, record_stages,
                          uniform_record)

DEFAULT_LAMBDA_GRID = np.logspace(-6, 2, 25)
"""Default lambda grid for "gcv" and "lcurve" (dimensionless lambda, 3 points a decade)."""

LAMBDA_RULES = ("gcv", "lcurve")
COORDINATES = ("modal", "nodal")


def check_lambda(value) -> float | str:
    """A positive lambda, or "gcv" / "lcurve"; a ValueError naming the field otherwise."""
    wrong = f"regularization (lambda) must be a positive number, 'gcv' or 'lcurve', got {value!r}"
    if isinstance(value, str):
        v = value.strip().lower()
        if v in LAMBDA_RULES:
            return v
        value = v
    if isinstance(value, bool):
        raise ValueError(wrong)
    try:
        lam = float(value)
    except (TypeError, ValueError):
        raise ValueError(wrong) from None
    if not (math.isfinite(lam) and lam > 0):
        raise ValueError(f"regularization (lambda) must be a positive number, got {value!r}")
    return lam


def check_lambda_grid(value) -> np.ndarray:
    """At least 5 positive, finite lambdas, sorted."""
    grid = np.asarray(value, dtype=float)
    if grid.ndim != 1 or grid.size < 5 or not np.all(np.isfinite(grid)) or np.any(grid <= 0):
        raise ValueError(f"identification.lambda_grid must be at least 5 positive numbers, got {value!r}")
    return np.sort(grid)


def check_bool(name: str, value) -> bool:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise ValueError(f"identification.{name} must be true or false, got {value!r}")


def identification_extra(problem) -> dict:
    """The ``[identification]`` keys beyond the common ones (the method-specific settings)."""
    return dict(getattr(problem.identification, "extra", {}) or {})


@dataclass(frozen=True)
class MethodTwoSettings:
    """The settings DP, DP+USC and MHE share (module docstring), validated."""

    regularization: float | str
    lambda_grid: np.ndarray = field(repr=False)
    modes: int
    static_correction: bool
    load_position: str
    coordinates: str


def method_two_settings(problem, regularization=None, modes=None, lambda_grid=None,
                        static_correction=None, load_position=None, coordinates=None,
                        unused: dict | None = None, method: str = "Method II") -> MethodTwoSettings:
    """Resolve the shared settings: keyword, else the problem's ``[identification]``, else default.

    ``unused``: the other keyword options the estimator was given and does not take; any that is
    set is a ValueError naming it and ``method``."""
    ignored = sorted(k for k, v in (unused or {}).items() if v is not None)
    if ignored:
        raise ValueError(f"identify (method {method}): option(s) {', '.join(ignored)} do not apply")
    ident = problem.identification
    extra = identification_extra(problem)
    if regularization is None:
        regularization = ident.regularization
    if modes is None:
        modes = ident.modes
    try:
        whole = not isinstance(modes, bool) and int(modes) == modes and modes >= 0
    except (TypeError, ValueError):
        whole = False
    if not whole:
        raise ValueError(f"identification.modes must be a non-negative integer, got {modes!r}")
    if static_correction is None:
        static_correction = extra.get("static_correction", True)
    if load_position is None:
        load_position = extra.get("load_position", "midpoint")
    if load_position not in LOAD_POSITIONS:
        raise ValueError(f"identification.load_position must be one of {LOAD_POSITIONS}, got {load_position!r}")
    if coordinates is None:
        coordinates = extra.get("coordinates", "modal")
    if coordinates not in COORDINATES:
        raise ValueError(f"identification.coordinates must be 'modal' or 'nodal', got {coordinates!r}")
    return MethodTwoSettings(
        regularization=check_lambda(regularization),
        lambda_grid=check_lambda_grid(extra.get("lambda_grid", DEFAULT_LAMBDA_GRID)
                                      if lambda_grid is None else lambda_grid),
        modes=int(modes), static_correction=check_bool("static_correction", static_correction),
        load_position=load_position, coordinates=coordinates)


@dataclass(frozen=True)
class RecordModel:
    """A record ready for Method II: its samples and the discrete model over them.

    ``t`` [s], ``z`` (N, k) measured moments [N m], ``h`` the sample interval [s], ``model`` the
    :class:`StateSpaceModel`, ``stages`` its matrices over the record, ``build_time_s``.
    """

    t: np.ndarray
    z: np.ndarray
    h: float
    model: StateSpaceModel
    stages: Stages
    build_time_s: float

    def info(self, settings: MethodTwoSettings) -> dict:
        """The model's part of an estimate's ``info``."""
        m = self.model
        return {"modes": settings.modes, "coordinates": m.coordinates, "n_states": m.n_states,
                "moment_scale_m": m.moment_scale, "load_position": settings.load_position,
                "static_correction": bool(settings.static_correction and settings.modes > 0),
                "model_build_time_s": self.build_time_s}


def record_model(problem, record, settings: MethodTwoSettings, samples=None) -> RecordModel:
    """Check the record (:func:`bwim.model.statespace.uniform_record`, or its result given as
    ``samples``), build (or reuse) the model and its stages; a ValueError if an axle never
    reaches the span within the record."""
    t, z, h = uniform_record(problem, record) if samples is None else samples
    t0 = time.perf_counter()
    model = model_for_problem(problem, h, modes=settings.modes, static_correction=settings.static_correction,
                              coordinates=settings.coordinates)
    stages = record_stages(problem, record, model, settings.load_position)
    if not stages.active.any(axis=0).all():
        missing = np.flatnonzero(~stages.active.any(axis=0)) + 1
        raise ValueError(f"record: axle(s) {missing.tolist()} are never on the span between "
                         f"t = {t[0]} and {t[-1]} s")
    return RecordModel(t=t, z=z, h=h, model=model, stages=stages, build_time_s=time.perf_counter() - t0)
