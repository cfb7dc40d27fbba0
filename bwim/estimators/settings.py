"""The settings of each estimator: one frozen, validated dataclass a method, the one place of every
default, unit and check.

* :class:`StaticSettings`: Method I (chapter section 3.4.1, Eqs. 3.56-3.59).
* :class:`MethodTwoSettings`: what DP, DP+USC and the MHE share (section 3.4.2): the
  regularisation and the state-space model over the record; :class:`DPSettings` adds the updated
  static component's iteration (Figure 3.7), :class:`MHESettings` the moving horizon.

Every field is reachable in three ways, resolved by :func:`settings_for`: the problem file's
``[identification]`` table (under the field's TOML key, :func:`toml_keys`, mostly its name), a
keyword option of :func:`bwim.identify` / the estimators (the field's name; it overrides the
table), and for some fields a ``bwim identify`` / ``bwim explain`` flag (:mod:`bwim.cli.identify`).  A key that
is not a setting of the method is a :class:`SettingKeyError` naming it, the method and the keys that
do apply, raised before anything is built; so is an ``[identification]`` key no method has.

An option given as None is not given (the table's value, else the default, applies).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
import copy
import difflib
import math
from pathlib import Path

import numpy as np

from bwim.influence import InfluenceLines
from bwim.model.statespace import LOAD_POSITIONS
from bwim.validation import check_finite_array, check_nonnegative, check_positive, shown

# ====================================================================== vocabularies
STATIC_SOLVERS = ("ipopt", "sqpmethod")
"""Method I's NLP solvers: Ipopt, or CasADi's SQP with a QP solver inside (``qpsol``)."""

DEFAULT_LAMBDA_GRID = tuple(float(v) for v in np.logspace(-6, 2, 25))
"""Default lambda grid for "gcv" and "lcurve" (dimensionless lambda, 3 points a decade)."""

LAMBDA_RULES = ("gcv", "lcurve")
COORDINATES = ("modal", "nodal")
USC_ACCELERATIONS = ("anderson", "none")

MHE_SOLVERS = ("direct", "hpipm", "osqp", "qpoases", "ipopt")
"""Solvers whose MHE window solutions agree with a dense least-squares solve to 1e-6 (tested);
"direct" is the condensed window's linear solve (:class:`bwim.estimators.mhe.window.DirectWindow`)."""

MHE_FORMULATIONS = ("condensed", "banded")
MHE_REGULARIZATIONS = ("usc", "tikhonov")

MHE_SOLVER_FORMULATIONS = {"hpipm": ("banded",), "osqp": ("condensed",), "qpoases": ("condensed",),
                           "ipopt": MHE_FORMULATIONS, "direct": ("condensed",)}
"""Formulations each MHE solver supports (verified to 1e-6).  Not listed: osqp on the banded form
(with active bounds it did not reach eps 1e-10 within 100000 ADMM iterations), hpipm on the
condensed form (its plugin needs the OCP stage structure), qpoases on the banded form (a dense
active-set method on thousands of variables)."""

MHE_DEFAULT_FORMULATION = {"hpipm": "banded", "osqp": "condensed", "qpoases": "condensed",
                           "ipopt": "condensed", "direct": "condensed"}
"""Formulation used when none is given: the fastest measured on the reference record
(scripts/compare_solvers_mhe.py; :mod:`bwim.estimators.mhe`)."""

MHE_MAX_LAMBDA = 1.0e15
"""Largest lambda the MHE takes (given, or in ``lambda_grid``).  Beyond 1 / eps (4.5e15) the data
term is below the round-off of the penalty, and the window QP solvers break down: measured on
the reference problem, OSQP stops at "maximum iterations" from lambda = 1e8 (a SolveError) and
CasADi's OSQP interface fails with an internal error at 1e100, 1e150 and 1e300.  DP's Riccati
recursion takes any lambda (1e300 gives 0 kN loads, flagged by :mod:`bwim.trust`)."""

MHE_DEFAULT_SOLVER = "direct"
"""MHE solver when none is given: the window's linear solve (its bounded windows by OSQP), the
fastest on the 120-state reference record (scripts/compare_solvers_mhe.py)."""


class SettingKeyError(ValueError):
    """A key or option that is not a setting of the method (or of any method, in a problem file)."""


def _setting(default, unit: str = "", toml: str | None = None):
    """A settings field: its default, its unit and, if it differs from the name, its TOML key."""
    return field(default=default, metadata={"unit": unit, "toml": toml})


# ====================================================================== checks
def _is_whole(value) -> bool:
    if isinstance(value, (bool, np.bool_)):
        return False
    if isinstance(value, (int, np.integer)):
        return True
    return isinstance(value, float) and value.is_integer()


def check_bool(name: str, value) -> bool:
    """True or false; a ValueError naming ``identification.<name>`` otherwise."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise ValueError(f"identification.{name} must be true or false, got {shown(value)}")


def check_choice(name: str, value, choices) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"identification.{name} must be one of {', '.join(map(repr, choices))}, "
                         f"got {shown(value)}")
    return value


def check_lambda(value) -> float | str:
    """A positive lambda, or "gcv" / "lcurve"; a ValueError naming the field otherwise."""
    wrong = (f"identification.regularization (lambda) must be a positive number, 'gcv' or 'lcurve', "
             f"got {shown(value)}")
    if isinstance(value, str):
        v = value.strip().lower()
        if v in LAMBDA_RULES:
            return v
        value = v
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(wrong)
    try:
        lam = float(value)
    except (TypeError, ValueError):
        raise ValueError(wrong) from None
    if not (math.isfinite(lam) and lam > 0):
        raise ValueError(f"identification.regularization (lambda) must be a positive number, got {shown(value)}")
    return lam


def check_lambda_grid(value) -> tuple[float, ...]:
    """At least 5 positive, finite lambdas, sorted."""
    try:
        grid = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        grid = np.zeros(0)
    if grid.ndim != 1 or grid.size < 5 or not np.all(np.isfinite(grid)) or np.any(grid <= 0):
        raise ValueError(f"identification.lambda_grid must be at least 5 positive numbers, got {shown(value)}")
    return tuple(float(v) for v in np.sort(grid))


def check_samples(name: str, value, minimum: int) -> int | str:
    """A whole number of samples >= ``minimum``, or seconds as a string like "0.25 s"."""
    if isinstance(value, str):
        v = value.strip().lower()
        try:
            sec = float(v[:-1]) if v.endswith("s") else None
        except ValueError:
            sec = None
        if sec is None:
            raise ValueError(f"identification.{name} must be samples or seconds like '0.25 s', got {shown(value)}")
        if not (math.isfinite(sec) and sec > 0):
            raise ValueError(f"identification.{name} must be positive, got {shown(value)}")
        return value
    if not _is_whole(value):
        raise ValueError(f"identification.{name} must be an integer number of samples, got {shown(value)}")
    if value < minimum:
        raise ValueError(f"identification.{name} must be at least {minimum} sample{'s' * (minimum > 1)}, "
                         f"got {int(value)}")
    return int(value)


def _check_options(name: str, value):
    if value is None:
        return None
    if not isinstance(value, dict):
        raise ValueError(f"identification.{name} must be a table, got {shown(value)}")
    return copy.deepcopy(value)        # the settings own their copy


def _check_record_model(settings) -> None:
    """The state-space record model's fields shared by Method II and the LFM (``modes``,
    ``static_correction``, ``load_position``, ``coordinates``), checked and normalised."""
    if not _is_whole(settings.modes) or settings.modes < 0:
        raise ValueError(f"identification.modes must be a non-negative integer, got {shown(settings.modes)}")
    _set(settings, "modes", int(settings.modes))
    _set(settings, "static_correction", check_bool("static_correction", settings.static_correction))
    check_choice("load_position", settings.load_position, LOAD_POSITIONS)
    check_choice("coordinates", settings.coordinates, COORDINATES)


def _set(obj, name, value):
    object.__setattr__(obj, name, value)


# ====================================================================== Method I
@dataclass(frozen=True)
class StaticSettings:
    """Method I (Eqs. 3.56-3.59): constant axle weights by a bound-constrained least squares.

    Attributes
    ----------
    solver : "ipopt" (default) or "sqpmethod" (CasADi's SQP, the chapter's fmincon, Eq. 3.59).
    weight_cap : upper bound of each axle weight when ``bounds`` is not given [N] (default 1e6).
    bounds : (lower, upper), each a number or one value an axle [N]; default ``(0, weight_cap)``.
    influence_lines : None or "fe" (the FE beam's, default), "closed-form" (Eq. 3.56), a CSV path
        (relative paths: from the problem file's folder when the problem file gives it, else the
        current folder) or an :class:`~bwim.influence.InfluenceLines`.
    weights : B of Eq. 3.58, (k, k) symmetric positive definite or its k diagonal entries;
        default the identity.  Its size and definiteness are checked against the record's sensors.
    qpsol : QP solver inside sqpmethod: "qrqp" (default, active set) or another CasADi conic.
    solver_options : nlpsol options merged over the quiet, tight defaults
        (:func:`bwim.estimators.static.solver_options`).
    """

    solver: str = _setting("ipopt")
    weight_cap: float = _setting(1.0e6, "N")
    bounds: tuple | None = _setting(None, "N")
    influence_lines: object = _setting(None)
    weights: tuple | None = _setting(None)
    qpsol: str = _setting("qrqp")
    solver_options: dict | None = _setting(None)

    def __post_init__(self):
        if not isinstance(self.solver, str) or self.solver not in STATIC_SOLVERS:
            raise ValueError(f"identification.solver = {shown(self.solver)} is not a Method I solver; the solver "
                             f"must be one of {', '.join(STATIC_SOLVERS)} (the MHE's is identification.mhe_solver)")
        _set(self, "weight_cap", check_positive("identification.weight_cap", self.weight_cap))
        if self.bounds is not None:
            _set(self, "bounds", _check_bounds_pair(self.bounds))
        il = self.influence_lines
        if not (il is None or isinstance(il, (str, Path, InfluenceLines))):
            raise ValueError(f"identification.influence_lines must be None, 'fe', 'closed-form', a CSV path "
                             f"or InfluenceLines, got {shown(il)}")
        if self.weights is not None:
            b = check_finite_array("identification.weights (B)", self.weights)
            if b.ndim not in (1, 2):
                raise ValueError(f"identification.weights (B) must be a matrix or its diagonal, got {shown(self.weights)}")
            _set(self, "weights", tuple(map(tuple, b.tolist())) if b.ndim == 2 else tuple(b.tolist()))
        if not isinstance(self.qpsol, str) or not self.qpsol:
            raise ValueError(f"identification.qpsol must be the name of a CasADi QP solver, got {shown(self.qpsol)}")
        _set(self, "solver_options", _check_options("solver_options", self.solver_options))


def _check_bounds_pair(bounds):
    try:
        lower, upper = bounds
    except (TypeError, ValueError):
        raise ValueError(f"identification.bounds must be a pair (lower, upper) of numbers or of one "
                         f"value an axle [N], got {shown(bounds)}") from None
    out = []
    for name, b in (("lower", lower), ("upper", upper)):
        try:
            arr = np.asarray(b, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"identification.bounds: {name} must be a number or one number an axle "
                             f"[N], got {shown(b)}") from None
        if arr.ndim > 1 or isinstance(b, (str, bool)) or np.any(np.isnan(arr)):
            raise ValueError(f"identification.bounds: {name} must be a number or one number an axle "
                             f"[N], not NaN, got {shown(b)}")
        out.append(float(arr) if arr.ndim == 0 else tuple(arr.tolist()))
    return tuple(out)


# ====================================================================== Method II
@dataclass(frozen=True)
class MethodTwoSettings:
    """What DP, DP+USC and the MHE share (section 3.4.2).

    Attributes
    ----------
    regularization : the dimensionless lambda (:meth:`~bwim.model.statespace.StateSpaceModel.load_penalty`,
        ``rho = lambda k g^2``), or "gcv" (default) / "lcurve" to choose it over ``lambda_grid``.
    lambda_grid : the lambdas "gcv" and "lcurve" choose from, at least 5 (default
        :data:`DEFAULT_LAMBDA_GRID`), kept sorted.
    modes : 0 (default) for all FE DOFs, m for the first m modes.
    static_correction : with a modal model, the static flexibility of the discarded modes in D_j
        (default true).
    load_position : "midpoint" (default) or "start": where the load held over [t_j, t_{j+1}) acts
        (:func:`bwim.model.statespace.record_stages`).
    coordinates : "modal" (default) or "nodal", for ``modes = 0``.
    """

    regularization: float | str = _setting("gcv")
    lambda_grid: tuple = field(default=DEFAULT_LAMBDA_GRID, repr=False, metadata={"unit": "", "toml": None})
    modes: int = _setting(0)
    static_correction: bool = _setting(True)
    load_position: str = _setting("midpoint")
    coordinates: str = _setting("modal")

    def __post_init__(self):
        _set(self, "regularization", check_lambda(self.regularization))
        _set(self, "lambda_grid", check_lambda_grid(self.lambda_grid))
        _check_record_model(self)


@dataclass(frozen=True)
class DPSettings(MethodTwoSettings):
    """DP and DP+USC (Eqs. 3.72-3.88, Figure 3.7): the shared Method II settings and USC's iteration.

    Attributes
    ----------
    usc_tolerance : step 8's tolerance on delta = ||P_k - P_(k-1)|| / ||P_k|| (default 1e-8).
    usc_max_iterations : iterations of steps 3-8 before giving up (default 500).
    usc_acceleration : "anderson" (default) or "none" (the plain iteration of Figure 3.7), see
        :func:`bwim.estimators.dp.updated_static_component`.
    """

    usc_tolerance: float = _setting(1e-8)
    usc_max_iterations: int = _setting(500)
    usc_acceleration: str = _setting("anderson")

    def __post_init__(self):
        super().__post_init__()
        _set(self, "usc_tolerance", check_positive("identification.usc_tolerance", self.usc_tolerance))
        if not _is_whole(self.usc_max_iterations) or self.usc_max_iterations < 1:
            raise ValueError(f"identification.usc_max_iterations must be a positive integer, "
                             f"got {shown(self.usc_max_iterations)}")
        _set(self, "usc_max_iterations", int(self.usc_max_iterations))
        check_choice("usc_acceleration", self.usc_acceleration, USC_ACCELERATIONS)


@dataclass(frozen=True)
class MHESettings(MethodTwoSettings):
    """The moving-horizon estimator (:mod:`bwim.estimators.mhe`): the shared Method II settings and
    the horizon's.

    Attributes
    ----------
    window : W, samples in the horizon (at least 2), or seconds as "0.25 s"; default None:
        :data:`bwim.estimators.mhe.DEFAULT_WINDOW_S`, at most
        :data:`~bwim.estimators.mhe.DEFAULT_WINDOW_MAX` samples.  At most the record's length.
    step : samples (or seconds) between window solves, TOML ``mhe_step``; default None: W / 5
        (:data:`~bwim.estimators.mhe.DEFAULT_STEP_FRACTION`), at least 1.  At most W.
    solver : :data:`MHE_SOLVERS`, TOML ``mhe_solver`` (default :data:`MHE_DEFAULT_SOLVER`).
    mhe_regularization : "usc" (default: the static component as a decision variable) or
        "tikhonov" (plain zeroth order, Eq. 3.73).
    arrival_cost : the exact arrival cost (default true).
    nonnegative : bound the loads on the span below by 0 (default false).
    load_cap : upper bound of each load on the span [N] (default None: none).
    rate_penalty : weight of ||P_j - P_(j-1)||^2 relative to the load penalty (default 0: none).
    formulation : "condensed" or "banded", TOML ``mhe_formulation``; default None: the solver's
        (:data:`MHE_DEFAULT_FORMULATION`).  Must suit the solver (:data:`MHE_SOLVER_FORMULATIONS`).
    solver_options : merged into the tuned solver options, TOML ``mhe_solver_options``
        (:func:`bwim.estimators.mhe.tuned_solver_options`).
    """

    window: int | str | None = _setting(None, "samples")
    step: int | str | None = _setting(None, "samples", toml="mhe_step")
    solver: str = _setting(MHE_DEFAULT_SOLVER, toml="mhe_solver")
    mhe_regularization: str = _setting("usc")
    arrival_cost: bool = _setting(True)
    nonnegative: bool = _setting(False)
    load_cap: float | None = _setting(None, "N")
    rate_penalty: float = _setting(0.0)
    formulation: str | None = _setting(None, toml="mhe_formulation")
    solver_options: dict | None = _setting(None, toml="mhe_solver_options")

    def __post_init__(self):
        super().__post_init__()
        lam = self.regularization
        if not isinstance(lam, str) and lam > MHE_MAX_LAMBDA:
            raise ValueError(f"identification.regularization (lambda) = {lam:g} is above {MHE_MAX_LAMBDA:g}, "
                             f"the most the MHE takes: its window solvers fail there (a lambda above ~1e4 "
                             f"already flattens the loads to 0)")
        if max(self.lambda_grid) > MHE_MAX_LAMBDA:
            raise ValueError(f"identification.lambda_grid goes up to {max(self.lambda_grid):g}, above "
                             f"{MHE_MAX_LAMBDA:g}, the most the MHE takes")
        if self.window is not None:
            _set(self, "window", check_samples("window", self.window, 2))
        if self.step is not None:
            _set(self, "step", check_samples("mhe_step", self.step, 1))
        if not isinstance(self.solver, str):
            raise ValueError(f"identification.mhe_solver must be a string, got {shown(self.solver)}")
        name = self.solver.strip().lower()
        if name not in MHE_SOLVERS:
            raise ValueError(f"identification.mhe_solver: unknown MHE solver {shown(self.solver)}; use one of "
                             f"{', '.join(MHE_SOLVERS)}")
        _set(self, "solver", name)
        if self.formulation is not None:
            check_choice("mhe_formulation", self.formulation, MHE_FORMULATIONS)
            if self.formulation not in MHE_SOLVER_FORMULATIONS[name]:
                raise ValueError(f"identification.mhe_formulation = {shown(self.formulation)} does not suit {name} "
                                 f"(use {', '.join(MHE_SOLVER_FORMULATIONS[name])})")
        check_choice("mhe_regularization", self.mhe_regularization, MHE_REGULARIZATIONS)
        _set(self, "arrival_cost", check_bool("arrival_cost", self.arrival_cost))
        _set(self, "nonnegative", check_bool("nonnegative", self.nonnegative))
        if self.load_cap is not None:
            _set(self, "load_cap", check_positive("identification.load_cap", self.load_cap))
        _set(self, "rate_penalty", check_nonnegative("identification.rate_penalty", self.rate_penalty))
        _set(self, "solver_options", _check_options("mhe_solver_options", self.solver_options))

    @property
    def formulation_used(self) -> str:
        """``formulation``, or the solver's default when none is given."""
        return self.formulation or MHE_DEFAULT_FORMULATION[self.solver]


# ====================================================================== Method II, latent force model
LFM_COMPONENTS = ("resonant", "bandpass", "matern32", "matern52")
LFM_SHARINGS = ("shared", "per-axle", "coupled", "delayed")


def _check_pairs(name: str, value, count: int | None = None):
    """Pairs (lower, upper) of positive numbers with lower < upper."""
    wrong = f"identification.{name} must be pairs [lower, upper] of positive numbers, lower < upper, got {shown(value)}"
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(wrong) from None
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 2 or not np.all(np.isfinite(arr)) or np.any(arr <= 0) \
            or np.any(arr[:, 0] >= arr[:, 1]):
        raise ValueError(wrong)
    if count is not None and arr.shape[0] != count:
        raise ValueError(f"identification.{name} must give {count} pair(s), one a resonant component, "
                         f"got {shown(value)}")
    return tuple(tuple(float(v) for v in r) for r in arr)


@dataclass(frozen=True)
class LFMSettings:
    """Method II with a learned dynamic-load prior (:mod:`bwim.estimators.lfm`).

    Attributes
    ----------
    modes : the bridge modes kept, as for DP (default 4: the static correction keeps the
        statics exact; the load prior's states come on top.  On the reference crossing at 200 Hz
        4 modes give the load errors and weights of 6 within the seeds' spread, ISO-A 0.549 against
        0.557 of the constant baseline's, ISO-C 0.427 against 0.419, at about 0.75 of the cost).
        0: every FE DOF (slow).
    static_correction : as for DP (:class:`MethodTwoSettings`), default true.
    load_position : as for DP, default "midpoint".
    coordinates : as for DP, default "modal".
    components : each axle's dynamic-load prior, TOML ``lfm_components``: a list of "resonant"
        (a damped mode), "bandpass" (the same mode with no power at 0 Hz, as an inertial force has),
        "matern32", "matern52"; default ("bandpass", "resonant"): the body mode with no power at
        0 Hz, the axle-hop mode as a plain resonance.  Measured on the reference set-up (200 Hz,
        5 % noise, seeds 1-6) against ("resonant", "resonant"): ISO-C 10 m/s load error 0.390 of the
        constant baseline's against 0.417, the gross error's spread over 200 crossings (a new road
        and noise each, hyperparameters held) 523 N against 748 N on ISO-C and 565 N against 728 N on
        ISO-A, and the axle weights' 95 % intervals covering 93-96.5 % of those crossings against
        100 % (the old prior's power at 0 Hz let the dynamic part take up part of the static
        weight, so its intervals were about twice the errors' spread); two forces 0.449 / 0.279
        at 5 % / 1 % noise against 0.427 / 0.278.  ("bandpass", "bandpass") is as good on the errors
        but its intervals cover only 73-87 % on ISO-C.
    sharing : "shared" (default: one set of hyperparameters for all axles), "per-axle", or
        "coupled" (each component a latent force shared by the axles with per-axle in-phase and
        quadrature gains plus each axle's own part of the same dynamics, so the axles' loads are
        correlated: :class:`bwim.estimators.lfm.kernels.CoupledPrior`; fitted from the shared
        prior's maximum), TOML ``lfm_sharing``.  On the ISO-C 10 m/s reference crossing
        (seeds 1-3; 4-6) "coupled" with three resonant components, frequency bounds (0.5, 3),
        (1.5, 6), (6, 40) and damping bounds (0.02, 1) gives 0.353; 0.359 of the constant baseline's
        load error, "shared" with the same components 0.368; 0.366 and the defaults 0.427; 0.407:
        most of the gain is the split body band, the coupling adds about 0.01 (the axles' coupling
        there is mostly the rear axle's delayed road, which no finite state captures).  Not the
        default: 24 hyperparameters against 9 and a slower fit.  "delayed": one latent road input
        drives the body-band components, each later axle meeting it delayed by its offset / speed
        (an all-pass Pade approximant), each axle its road through its own in-phase and quadrature
        gains plus its own residual of the same dynamics; the other components each axle's own
        (:class:`bwim.estimators.lfm.kernels.DelayedPrior`,
        :data:`bwim.estimators.lfm.estimator.ROAD_BAND_HZ`; fitted from the shared prior's maximum).
        With components bandpass, bandpass, resonant and the three-component bounds above it gives
        0.327; 0.356 on ISO-C (seeds 1-3; 4-6; the defaults 0.390 over 1-6) and 0.489 on ISO-A
        20 m/s (0.562), the likelihood 24.5 nats a record above the default's, at about 10x its
        time (scripts/lfm_delayed.py).  Not the default.
    frequency_bounds : [Hz] one (lower, upper) a resonant component, TOML
        ``lfm_frequency_bounds``; default (0.5, 6) for the first, (6, 40) for the second, (0.5, 40)
        beyond.
    damping_bounds : damping ratio bounds of the resonant components, TOML ``lfm_damping_bounds``
        (default (0.005, 1)).
    length_bounds : [s] Matern length-scale bounds, TOML ``lfm_length_bounds`` (default (0.005, 2)).
    sigma_bounds : bounds of each component's standard deviation as a fraction of the load scale
        (the mean constant-load fit of an axle), TOML ``lfm_sigma_bounds`` (default (1e-4, 1)).
    noise_bounds : bounds of each sensor's noise standard deviation as a fraction of its record's
        standard deviation, TOML ``lfm_noise_bounds`` (default (1e-4, 0.5)).
    starts : Ipopt starts of the hyperparameter fit, TOML ``lfm_starts`` (default 3; those
        after two that agree are skipped, :func:`bwim.estimators.lfm.likelihood.fit`).
    weight_prior_std : [N] the static weights' prior standard deviation (diffuse), TOML
        ``lfm_weight_prior_std`` (default 1e6).
    hyperparameters : fixed hyperparameters instead of the fit (physical values in the order of
        :meth:`bwim.estimators.lfm.likelihood.LFMStructure.names`: per component f [Hz], zeta,
        sigma [N] or ell [s], sigma [N]; then each sensor's noise [N m]), TOML
        ``lfm_hyperparameters``; default None: fitted by maximum likelihood.
    """

    modes: int = _setting(4)
    static_correction: bool = _setting(True)
    load_position: str = _setting("midpoint")
    coordinates: str = _setting("modal")
    components: tuple = _setting(("bandpass", "resonant"), toml="lfm_components")
    sharing: str = _setting("shared", toml="lfm_sharing")
    frequency_bounds: tuple | None = _setting(None, "Hz", toml="lfm_frequency_bounds")
    damping_bounds: tuple = _setting((0.005, 1.0), toml="lfm_damping_bounds")
    length_bounds: tuple = _setting((0.005, 2.0), "s", toml="lfm_length_bounds")
    sigma_bounds: tuple = _setting((1e-4, 1.0), toml="lfm_sigma_bounds")
    noise_bounds: tuple = _setting((1e-4, 0.5), toml="lfm_noise_bounds")
    starts: int = _setting(3, toml="lfm_starts")
    weight_prior_std: float = _setting(1.0e6, "N", toml="lfm_weight_prior_std")
    hyperparameters: tuple | None = _setting(None, toml="lfm_hyperparameters")

    def __post_init__(self):
        _check_record_model(self)
        comps = (self.components,) if isinstance(self.components, str) else self.components
        try:
            comps = tuple(comps)
        except TypeError:
            comps = ()
        if not comps or not all(isinstance(c, str) and c in LFM_COMPONENTS for c in comps):
            raise ValueError(f"identification.lfm_components must be a list of {', '.join(map(repr, LFM_COMPONENTS))}, "
                             f"got {shown(self.components)}")
        _set(self, "components", comps)
        check_choice("lfm_sharing", self.sharing, LFM_SHARINGS)
        n_res = sum(c in ("resonant", "bandpass") for c in comps)
        if self.frequency_bounds is not None:
            _set(self, "frequency_bounds", _check_pairs("lfm_frequency_bounds", self.frequency_bounds, n_res))
        _set(self, "damping_bounds", _check_pairs("lfm_damping_bounds", self.damping_bounds, 1)[0])
        _set(self, "length_bounds", _check_pairs("lfm_length_bounds", self.length_bounds, 1)[0])
        _set(self, "sigma_bounds", _check_pairs("lfm_sigma_bounds", self.sigma_bounds, 1)[0])
        _set(self, "noise_bounds", _check_pairs("lfm_noise_bounds", self.noise_bounds, 1)[0])
        if not _is_whole(self.starts) or self.starts < 1:
            raise ValueError(f"identification.lfm_starts must be a positive integer, got {shown(self.starts)}")
        _set(self, "starts", int(self.starts))
        _set(self, "weight_prior_std", check_positive("identification.lfm_weight_prior_std", self.weight_prior_std))
        if self.hyperparameters is not None:
            v = check_finite_array("identification.lfm_hyperparameters", self.hyperparameters)
            # a coupled prior's gains are signed (the estimator checks its positive ones)
            if v.ndim != 1 or (np.any(v <= 0) and self.sharing not in ("coupled", "delayed")):
                raise ValueError(f"identification.lfm_hyperparameters must be a list of positive numbers, "
                                 f"got {shown(self.hyperparameters)}")
            _set(self, "hyperparameters", tuple(float(x) for x in v))

    # what the shared Method II model checks read (bwim.sizes.check_method_two): no lambda grid
    regularization = 1.0
    lambda_grid = ()

    @property
    def resonant_bounds(self) -> tuple:
        """(lower, upper) [Hz] of each resonant component (the defaults where none are given)."""
        if self.frequency_bounds is not None:
            return self.frequency_bounds
        n = sum(c in ("resonant", "bandpass") for c in self.components)
        return tuple([(0.5, 6.0), (6.0, 40.0)][i] if i < 2 else (0.5, 40.0) for i in range(n))


# ====================================================================== the joint geometry NLP
GEOMETRY_WEIGHTINGS = ("noise", "none")
GEOMETRY_WHITENINGS = ("ar2", "none")


@dataclass(frozen=True)
class GeometrySettings:
    """The joint geometry-and-weight NLP (:mod:`bwim.estimators.geometry`).

    Attributes
    ----------
    weighting : "noise" (default: each gauge's residual over its noise sigma, the maximum-likelihood
        B of Eq. 3.55) or "none" (B = I).
    whitening : "ar2" (default: each gauge's residual prewhitened by an AR(2) model fitted to the
        residual of a first fit, the likelihood of correlated errors) or "none".
    acceleration : fit a constant acceleration per vehicle (default false: constant speed).
    max_acceleration : its bound [m/s^2] (default 3).
    min_spacing, max_spacing : bounds of each axle spacing [m] (default 0.8 and 12, the detection's).
    weight_cap : upper bound of each axle weight [N] (default 1e6); the lower bound is 0.
    min_speed, max_speed : speed bounds [m/s] (default 2 and 60); speed_range : the speed stays
        within this fraction of its start (default 0.2); entry_range : the entry time within this of
        its start [s] (default 0.5).
    starts : Ipopt runs at the chosen counts: the best candidate's solution and up to 4 perturbed
        starts (speed +-start_speed_step, then entry +-1 sample); default 3.  start_speed_step
        default 0.02.
    count_candidates : try K - 1 and K + 1 axles per vehicle, chosen by BIC (default true).
    criterion_penalty : c of BIC = m ln(E/m) + c q ln(m) (default 3; 1 is Schwarz's).
    min_axle_fraction : a count candidate with an axle lighter than this fraction of the vehicle's
        gross, or a spacing at min_spacing, is not chosen (default 0.05).
    max_axles : largest count tried (default 9); split_spacing : the gap of a split axle [m]
        (default 1.3, a tandem's).
    max_samples : the event is decimated to at most this many samples (default 800);
        sample_bucket : padded to a multiple of this (default 128), so events share solvers.
    kink_samples : each kink of the influence lines is averaged over the distance the vehicle
        covers in this many (decimated) samples (a C1 model, :mod:`bwim.estimators.geometry`);
        default 1; 0 for the exact piecewise-linear lines.
    solver_options : nlpsol options merged over the quiet, tight defaults.
    """

    weighting: str = _setting("noise")
    whitening: str = _setting("ar2")
    acceleration: bool = _setting(False)
    max_acceleration: float = _setting(3.0, "m/s^2")
    min_spacing: float = _setting(0.8, "m")
    max_spacing: float = _setting(12.0, "m")
    weight_cap: float = _setting(1.0e6, "N")
    min_speed: float = _setting(2.0, "m/s")
    max_speed: float = _setting(60.0, "m/s")
    speed_range: float = _setting(0.2)
    entry_range: float = _setting(0.5, "s")
    starts: int = _setting(3)
    start_speed_step: float = _setting(0.02)
    count_candidates: bool = _setting(True)
    criterion_penalty: float = _setting(3.0)
    min_axle_fraction: float = _setting(0.05)
    max_axles: int = _setting(9)
    split_spacing: float = _setting(1.3, "m")
    max_samples: int = _setting(800)
    sample_bucket: int = _setting(128)
    kink_samples: float = _setting(1.0)
    solver_options: dict | None = _setting(None)

    def __post_init__(self):
        check_choice("weighting", self.weighting, GEOMETRY_WEIGHTINGS)
        check_choice("whitening", self.whitening, GEOMETRY_WHITENINGS)
        _set(self, "acceleration", check_bool("acceleration", self.acceleration))
        _set(self, "count_candidates", check_bool("count_candidates", self.count_candidates))
        for name in ("max_acceleration", "min_spacing", "max_spacing", "weight_cap", "min_speed", "max_speed",
                     "speed_range", "entry_range", "start_speed_step", "split_spacing", "criterion_penalty",
                     "min_axle_fraction"):
            _set(self, name, check_positive(f"geometry.{name}", getattr(self, name)))
        for lo, hi in (("min_spacing", "max_spacing"), ("min_speed", "max_speed")):
            if not getattr(self, hi) > getattr(self, lo):
                raise ValueError(f"geometry.{hi} = {getattr(self, hi)!r} must exceed geometry.{lo} = "
                                 f"{getattr(self, lo)!r}")
        for name, low in (("starts", 1), ("max_axles", 2), ("max_samples", 16), ("sample_bucket", 1)):
            value = getattr(self, name)
            if not _is_whole(value) or value < low:
                raise ValueError(f"geometry.{name} must be an integer >= {low}, got {shown(value)}")
            _set(self, name, int(value))
        _set(self, "kink_samples", check_nonnegative("geometry.kink_samples", self.kink_samples))
        _set(self, "solver_options", _check_options("solver_options", self.solver_options))


# ====================================================================== resolution
SETTINGS = {"static": StaticSettings, "dp": DPSettings, "dp-usc": DPSettings, "mhe": MHESettings,
            "lfm": LFMSettings}
"""The settings class of each method."""

METHODS = tuple(SETTINGS)

_CLASSES = (StaticSettings, DPSettings, MHESettings, LFMSettings)


def toml_keys(cls) -> dict[str, str]:
    """{``[identification]`` key: field name} of a settings class."""
    return {(f.metadata.get("toml") or f.name): f.name for f in fields(cls)}


IDENTIFICATION_KEYS = tuple(sorted({k for cls in _CLASSES for k in toml_keys(cls)}))
"""Every key an ``[identification]`` table may have: the union of the methods' TOML keys."""


def _refusal(where: str, label: str, keys, valid, of: str) -> str:
    """The one-line refusal of ``keys``: which they are (each with a near valid key, if any) and the
    valid keys."""
    named = []
    for k in sorted(keys):
        near = difflib.get_close_matches(k, valid, n=1)
        named.append(f"{k!r}" + (f" (did you mean {near[0]!r}?)" if near else ""))
    return f"{where}: {label}: {', '.join(named)}; {of}: {', '.join(valid)}"


def check_table(values: dict) -> dict:
    """Validate an ``[identification]`` table: every key known, every value valid as its method's
    settings check it.  Returns {settings class: the settings the table gives}."""
    unknown = set(values) - set(IDENTIFICATION_KEYS)
    if unknown:
        raise SettingKeyError(_refusal("problem: [identification]", "keys that apply to no method", unknown,
                                       IDENTIFICATION_KEYS, "keys of [identification]"))
    return {cls: cls(**{name: values[key] for key, name in toml_keys(cls).items() if key in values})
            for cls in _CLASSES}


def check_options(method: str, options: dict) -> None:
    """A :class:`SettingKeyError` if an option is not a setting of ``method``."""
    cls = settings_class(method)
    valid = sorted(f.name for f in fields(cls))
    bad = set(options) - set(valid)
    if bad:
        raise SettingKeyError(_refusal(f"identify (method {method})", "options that do not apply", bad, valid,
                                       f"options of {method}"))


def settings_class(method: str):
    if method not in SETTINGS:
        raise ValueError(f"identify: method must be one of {', '.join(METHODS)}, got {shown(method)}")
    return SETTINGS[method]


def with_options(settings, method: str, **options):
    """``settings`` (of ``method``) with ``options`` in place of its values (None: not given)."""
    cls = settings_class(method)
    if type(settings) is not cls:
        raise ValueError(f"identify (method {method}): settings must be a {cls.__name__}, got "
                         f"{type(settings).__name__}")
    check_options(method, options)
    given = {k: v for k, v in options.items() if v is not None}
    return replace(settings, **given) if given else settings


def settings_for(method: str, problem=None, **options):
    """The settings of ``method``: the problem's ``[identification]`` values for the keys of that
    method (the defaults without a problem), overridden by ``options`` (field names; None: not
    given).  An option that is not a setting of the method is a :class:`SettingKeyError`; a bad
    value a ValueError naming ``identification.<key>``."""
    cls = settings_class(method)
    check_options(method, options)
    base = cls() if problem is None else problem.identification.settings(method)
    il = getattr(base, "influence_lines", None)
    if (isinstance(il, str) and il not in ("fe", "closed-form") and options.get("influence_lines") is None
            and problem is not None):
        base = replace(base, influence_lines=str(problem.resolve_path(il)))   # from the problem's folder
    return with_options(base, method, **options)


def resolve(method: str, problem, settings=None, options: dict | None = None):
    """What an estimator runs with: ``settings`` (if given) or the problem's, with ``options``."""
    if settings is None:
        return settings_for(method, problem, **(options or {}))
    return with_options(settings, method, **(options or {}))
