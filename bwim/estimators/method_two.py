"""What Method II's estimators share: the record's model (DP, DP+USC, MHE).

:func:`bwim.estimators.dp.identify_dp` and :func:`bwim.estimators.mhe.identify_mhe` take the same
shared settings (:class:`bwim.estimators.settings.MethodTwoSettings`: the regularisation, the
lambda grid, the modes, the static correction, the load position and the coordinates) and build
the same discrete model over a record (:mod:`bwim.model.statespace`); the model is built here
once, so the two estimators cannot drift apart in what a setting means.
"""
from __future__ import annotations

from dataclasses import dataclass
import time

import numpy as np

from bwim.estimators.settings import MethodTwoSettings
from bwim.sizes import check_method_two
from bwim.model.statespace import Stages, StateSpaceModel, model_for_problem, record_stages, uniform_record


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
        """The model's part of an estimate's ``details`` (plain values)."""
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
    # refuse a model and record that cannot fit in memory or time, before building anything
    check_method_two(problem, t.size, settings, "mhe" if hasattr(settings, "window") else "dp")
    t0 = time.perf_counter()
    model = model_for_problem(problem, h, modes=settings.modes, static_correction=settings.static_correction,
                              coordinates=settings.coordinates)
    stages = record_stages(problem, record, model, settings.load_position)
    if not stages.active.any(axis=0).all():
        missing = np.flatnonzero(~stages.active.any(axis=0)) + 1
        raise ValueError(f"record: axle(s) {missing.tolist()} are never on the span between "
                         f"t = {t[0]} and {t[-1]} s")
    return RecordModel(t=t, z=z, h=h, model=model, stages=stages, build_time_s=time.perf_counter() - t0)
