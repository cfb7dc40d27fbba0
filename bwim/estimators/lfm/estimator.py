"""identify_lfm: Method II with a dynamic-load prior learned from the record.

1. The record's bridge model (:func:`bwim.estimators.method_two.record_model`, as DP builds it).
2. A load scale ``L0`` and a first guess of each sensor's noise from the constant-load least
   squares (the static moments of unit loads at the axles' positions, Eq. 3.75 in the steady
   state), which set the internal units and the bounds (:class:`~bwim.estimators.settings.LFMSettings`).
3. The hyperparameters (frequencies, damping ratios, standard deviations of each component, the
   noise of each sensor) by maximum marginal likelihood (:mod:`bwim.estimators.lfm.likelihood`),
   with standard errors from the curvature; or fixed (``hyperparameters``).
4. The Kalman filter and smoother of the augmented model with those values
   (:mod:`bwim.estimators.lfm.smoother`): the posterior mean and standard deviation of every load
   ``P_j``, of the static weights (the constant states) and of the gross weight.

**Fallback.**  When no Ipopt start succeeds (a record too short for its frequencies to be
identified, or the noise so high that the likelihood is flat) the start values (the middle of the
bounds) are used and ``details["lfm_fit_fallback"]`` says so; :mod:`bwim.trust` flags it
(``lfm_fit_failed``), and a standard deviation, a length scale or a noise at a telling bound
(``lfm_hyperparameter_at_bound``, :data:`bwim.trust.LFM_FLAGGED_BOUNDS`).  A curvature that is
not positive definite (a hyperparameter the record does not determine) leaves the standard errors
None.
"""
from __future__ import annotations

import math
import time

import numpy as np

from bwim.estimate import Estimate, SolverReport
from bwim.estimators.lfm import smoother as KS
from bwim.estimators.lfm.augmented import augmented_model, log_likelihood_physical
from bwim.estimators.lfm.kernels import (PARAMETERS, RESONANT_KINDS, CoupledPrior, DelayedPrior, LoadPrior,
                                         delayed_continuous, drift_norm_bound, output_index, squarings_for)
from bwim.estimators.lfm.likelihood import LFMStructure, fit, likelihood_graph
from bwim.estimators.method_two import record_model
from bwim.estimators.settings import LFMSettings, resolve
from bwim.validation import shown
from bwim.model.statespace import loads_at_samples
from bwim.threads import single_threaded


def constant_fit(model, stages, z):
    """Constant axle loads by least squares on the steady-state moments, and the residual's
    standard deviation per sensor: ``(w [N], residual_std [N m])``."""
    N, a = stages.active.shape
    S = model.static_moments(stages.positions.reshape(-1)).reshape(N, a, -1)   # (N, a, k)
    S = np.where(stages.active[:, :, None], S, 0.0)
    A = S.transpose(0, 2, 1).reshape(-1, a)
    w, *_ = np.linalg.lstsq(A, z.reshape(-1), rcond=None)
    r = (z.reshape(-1) - A @ w).reshape(z.shape)
    return w, r.std(axis=0)


def parameter_bounds(settings: LFMSettings, structure: LFMStructure, z_std, L0, unit):
    """(lower, upper, starts) of theta (logs, internal units); starts spread the frequencies."""
    if structure.coupled:
        return _coupled_bounds(settings, structure, z_std, unit)
    if structure.delayed:
        return _delayed_bounds(settings, structure, z_std, unit)
    lo, hi, mid = [], [], []
    res_bounds = list(settings.resonant_bounds)
    per_group_lo, per_group_hi = [], []
    r = 0
    for kind in structure.kinds:
        if kind in RESONANT_KINDS:
            fb = res_bounds[r]
            r += 1
            per_group_lo += [fb[0], settings.damping_bounds[0], settings.sigma_bounds[0]]
            per_group_hi += [fb[1], settings.damping_bounds[1], settings.sigma_bounds[1]]
        else:
            per_group_lo += [settings.length_bounds[0], settings.sigma_bounds[0]]
            per_group_hi += [settings.length_bounds[1], settings.sigma_bounds[1]]
    for _ in range(structure.groups):
        lo += per_group_lo
        hi += per_group_hi
    nlo = settings.noise_bounds[0] * z_std / unit
    nhi = settings.noise_bounds[1] * z_std / unit
    lo = np.log(np.concatenate([lo, np.maximum(nlo, 1e-12)]))
    hi = np.log(np.concatenate([hi, np.maximum(nhi, 2e-12)]))
    return lo, hi


def _coupled_bounds(settings: LFMSettings, structure: LFMStructure, z_std, unit):
    """(lower, upper) of a coupled structure's theta: the logs' bounds as for the shared prior
    (axle 1's gain and every axle's own sigma under ``sigma_bounds``), the signed gains within
    +-``sigma_bounds[1]`` (of the load scale), not logs."""
    lo, hi = [], []
    res_bounds = list(settings.resonant_bounds)
    r = 0
    slo, shi = np.log(settings.sigma_bounds)
    for kind in structure.kinds:
        if kind in RESONANT_KINDS:
            fb = res_bounds[r]
            r += 1
            lo += [math.log(fb[0]), math.log(settings.damping_bounds[0])]
            hi += [math.log(fb[1]), math.log(settings.damping_bounds[1])]
        else:
            lo.append(math.log(settings.length_bounds[0]))
            hi.append(math.log(settings.length_bounds[1]))
        m = 2 if kind != "matern52" else 3
        a = structure.n_axles
        lo += [slo] + [-settings.sigma_bounds[1]] * (m * (a - 1)) + [slo] * a
        hi += [shi] + [settings.sigma_bounds[1]] * (m * (a - 1)) + [shi] * a
    nlo = np.log(np.maximum(settings.noise_bounds[0] * z_std / unit, 1e-12))
    nhi = np.log(np.maximum(settings.noise_bounds[1] * z_std / unit, 2e-12))
    return np.concatenate([lo, nlo]), np.concatenate([hi, nhi])


ROAD_BAND_HZ = 6.0
"""With ``lfm_sharing = "delayed"`` a resonant component whose frequency's lower bound is below
this [Hz] (a body mode) is driven by the delayed road; the others (the axle hop, whose band lies
beyond the delay's Pade approximant at the reference speeds, and the Matern components) are each
axle's own."""


def axle_delays(stages, h: float) -> tuple:
    """tau_i = (offset_i - offset_1) / speed [s] of every axle from the stages' axle positions
    (constant speed; the positions are the axles' along the bridge at each stage)."""
    pos = np.asarray(stages.positions, float)
    speed = float(np.mean(np.diff(pos[:, 0]))) / h if pos.shape[0] > 1 else 0.0
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"identification.lfm_sharing: 'delayed' needs a vehicle moving forward, speed {speed:g} m/s")
    return tuple(max(0.0, float(np.mean(pos[:, 0] - pos[:, i])) / speed) for i in range(pos.shape[1]))


def road_components(settings: LFMSettings) -> tuple:
    """Per component, True where the delayed road drives it (:data:`ROAD_BAND_HZ`)."""
    bounds = iter(settings.resonant_bounds)
    return tuple(bool(c in RESONANT_KINDS and next(bounds)[0] < ROAD_BAND_HZ) for c in settings.components)


def delayed_structure(settings: LFMSettings, stages, h: float, k: int) -> LFMStructure:
    """The :class:`LFMStructure` of ``lfm_sharing = "delayed"``."""
    return LFMStructure(tuple(settings.components), stages.n_axles, k, False, False, axle_delays(stages, h),
                        road_components(settings))


def _delayed_bounds(settings: LFMSettings, structure: LFMStructure, z_std, unit):
    """(lower, upper) of a delayed structure's theta: dynamics as for the shared prior, axle 1's
    gain on its own road and the own sigmas under ``sigma_bounds`` (logs), the signed gains within
    +-``sigma_bounds[1]``."""
    res_bounds = iter(settings.resonant_bounds)
    dyn = {}
    for c, kind in enumerate(structure.kinds):
        if kind in RESONANT_KINDS:
            fb = next(res_bounds)
            dyn[c] = ([math.log(fb[0]), math.log(settings.damping_bounds[0])],
                      [math.log(fb[1]), math.log(settings.damping_bounds[1])])
        else:
            dyn[c] = ([math.log(settings.length_bounds[0])], [math.log(settings.length_bounds[1])])
    lo, hi = [], []
    slo, shi = np.log(settings.sigma_bounds)
    c = -1
    for name, signed in structure._delayed_names():
        head = name.split(": ")[0]
        if head in ("road", "own"):
            cc = int(name.split(" ")[-2]) - 1
            if cc != c:
                c, r = cc, 0
            lo.append(dyn[c][0][r])
            hi.append(dyn[c][1][r])
            r += 1
        elif signed:
            lo.append(-settings.sigma_bounds[1] / structure.signed_unit)
            hi.append(settings.sigma_bounds[1] / structure.signed_unit)
        else:
            lo.append(slo)
            hi.append(shi)
    nlo = np.log(np.maximum(settings.noise_bounds[0] * z_std / unit, 1e-12))
    nhi = np.log(np.maximum(settings.noise_bounds[1] * z_std / unit, 2e-12))
    return np.concatenate([lo, nlo]), np.concatenate([hi, nhi])


def _delayed_starts(first_theta, structure: LFMStructure, lo, hi):
    """A delayed fit's start from the shared prior's maximum ``first_theta`` (same components):
    its dynamics and noise kept, each axle driven by its own road (axle j from road j in phase)
    and its residual with half the shared variance each, no cross gains, the own components'
    sigmas the shared one."""
    th = list(first_theta)
    out, i = [], 0
    a = structure.n_axles
    for kind, rd in zip(structure.kinds, structure.road):
        nd = len(PARAMETERS[kind]) - 1
        out += th[i:i + nd]
        ls = th[i + nd]
        i += nd + 1
        m = 3 if kind == "matern52" else 2
        if rd:
            # sigma split evenly between each axle's own road and its residual: the shared
            # prior's variances, half of each axle's load coherent with the others'
            half = ls - 0.5 * math.log(2.0)
            for j in range(a):
                for ii in (ii for ii in range(a) if structure.takes(j, ii)):
                    if ii == j == 0:
                        out.append(half)
                    else:           # on the component's load state (a band-pass mode's is its second)
                        g = [0.0] * m
                        if ii == j:
                            g[output_index(kind)] = math.exp(half) / structure.signed_unit
                        out += g
            out += [half] * a
        else:
            out += [ls] * a
    out += th[i:]
    return [np.clip(np.asarray(out, float), lo, hi)]


def _starts(structure, lo, hi, noise_guess, count):
    """Start points: frequencies and length scales at 1/2, then 0.85, 0.15, 0.3, 0.7 of their
    log range, damping 0.1, sigma 5 % of the load scale, the noise at its first guess.  The
    second start sits high in the range: on the two-force benchmark at 1 % noise the likelihood
    has a local maximum near 1.9 Hz that the starts at 1/2 and 1/4 (1.7 and 0.9 Hz) both reach,
    18-90 nats below the 5 Hz one a start at 0.85 (4.1 Hz) finds."""
    names = [n.split(" ")[-1] for n in structure.names()]
    signed = structure.signed()
    starts = []
    for s in range(count):
        frac = (0.5, 0.85, 0.15, 0.3, 0.7)[s % 5]
        th = lo + 0.5 * (hi - lo)
        for i, nm in enumerate(names):
            if nm in ("frequency_hz", "length_s"):
                th[i] = lo[i] + frac * (hi[i] - lo[i])
            elif nm == "damping":
                th[i] = math.log(0.1)
            elif signed[i]:
                th[i] = 0.0          # a coupled prior's other axles start uncoupled
            elif nm in ("sigma_n", "gain_n"):
                th[i] = math.log(0.05)
        th[-structure.n_sensors:] = np.log(noise_guess)
        starts.append(np.clip(th, lo, hi))
    return starts


def _coupled_starts(settings, structure, stages, h, Fpart, g, z, unit, L0, z_std, noise_guess, lo, hi):
    """A coupled fit's start: the uncoupled (shared) prior of the same components fitted first
    (a smaller, well-conditioned likelihood), its dynamics and noise kept, each component's
    sigma split between axle 1's gain and the axles' own parts (the other axles' gains 0: the
    start is the shared prior's loads' covariance).  Falls back to :func:`_starts` if that fit fails."""
    shared = LFMStructure(structure.kinds, structure.n_axles, structure.n_sensors, True)
    slo, shi = parameter_bounds(settings, shared, z_std, L0, unit)
    sgraph = graph_for(shared, stages, h, shi)
    sp = sgraph.pack(Fpart, stages.Q / g, stages.G, stages.D / g, z / unit, settings.weight_prior_std / L0)
    first = fit(sgraph, sp, _starts(shared, slo, shi, noise_guess, settings.starts), slo, shi)
    if structure.delayed:
        if not first.success:
            return [np.clip(lo + 0.5 * (hi - lo), lo, hi)]
        return _delayed_starts(first.theta, structure, lo, hi)
    if not first.success:
        return _starts(structure, lo, hi, noise_guess, settings.starts)
    th = list(first.theta)
    out, i = [], 0
    a = structure.n_axles
    for kind in structure.kinds:
        nd = len(PARAMETERS[kind]) - 1
        out += th[i:i + nd]
        ls = th[i + nd]
        i += nd + 1
        m = 3 if kind == "matern52" else 2
        out += [ls - 0.5 * math.log(2.0)] + [0.0] * (m * (a - 1)) + [ls - 0.5 * math.log(2.0)] + [ls] * (a - 1)
    out += th[i:]
    return [np.clip(np.asarray(out, float), lo, hi)]


def priors_from_values(structure: LFMStructure, values, L0: float, unit: float):
    """(per-axle LoadPrior with sigma in N, or one CoupledPrior with gains in N; noise std [N m])
    from theta's values (internal)."""
    if structure.delayed:
        rk, rdyn, gains, ok, odyn, osig, noise = structure.split_delayed(list(values))
        prior = DelayedPrior(rk, rdyn, tuple(tuple(tuple(tuple(v * L0 for v in gi) for gi in gj) for gj in gc)
                                             for gc in gains),
                             ok, odyn, tuple(tuple(v * L0 for v in sg) for sg in osig), structure.delays)
        return prior, np.asarray(noise, float) * unit
    if structure.coupled:
        dyn, gains, resid, noise = structure.split_coupled(list(values))
        prior = CoupledPrior(structure.kinds, dyn, tuple(tuple(tuple(v * L0 for v in gi) for gi in g) for g in gains),
                             tuple(tuple(v * L0 for v in r) for r in resid))
        return prior, np.asarray(noise, float) * unit
    axle_params, noise = structure.split(list(values))
    priors = []
    for comps in axle_params:
        pars = tuple(tuple(v * L0 if name == "sigma_n" else v for v, name in zip(c, PARAMETERS[k]))
                     for k, c in zip(structure.kinds, comps))
        priors.append(LoadPrior(structure.kinds, pars))
    return priors, np.asarray(noise, float) * unit


def graph_for(structure: LFMStructure, stages, h: float, hi):
    """The likelihood graph of ``stages`` (cached), its Taylor exponential's squarings set by the
    upper bounds ``hi`` (logs) so that every admissible hyperparameter is discretised exactly."""
    if structure.delayed:
        # the road block's Van Loan matrix [[-F, B B^T], [0, F^T]] at the dynamics' upper bounds
        rk, rdyn, _, ok, odyn, _, _ = structure.split_delayed(list(np.exp(hi)))
        bound = max([drift_norm_bound(kd, (*d, 1.0)) for kd, d in zip(ok, odyn)] + [0.0])
        if rk:
            Fr, Br = delayed_continuous(rk, rdyn, structure.delays)
            bound = max(bound, float(np.abs(Fr).sum(axis=0).max() + np.abs(Br @ Br.T).sum(axis=0).max()))
        return likelihood_graph(structure, stages.n_states, stages.n_stages, h, squarings_for(2 * bound * h),
                                stages.F_blocks is not None)
    if structure.coupled:
        upper = [(*d, 1.0) for d in structure.split_coupled(list(np.exp(hi)))[0]]
    else:
        upper = structure.split(list(np.exp(hi)))[0][0]
    bound = max(drift_norm_bound(kd, par) for kd, par in zip(structure.kinds, upper))
    return likelihood_graph(structure, stages.n_states, stages.n_stages, h, squarings_for(2 * bound * h),
                            stages.F_blocks is not None)


@single_threaded
def identify_lfm(problem, record, settings: LFMSettings | None = None, **options) -> Estimate:
    """Identify axle weights and loads with a learned latent-force prior (module docstring).

    Parameters
    ----------
    problem, record : as :func:`bwim.estimators.dp.identify_dp`.
    settings : :class:`~bwim.estimators.settings.LFMSettings` (default: the problem's).
    **options : its fields in place of the settings' values.

    Returns
    -------
    Estimate
        ``method="lfm"``; ``axle_weights`` the posterior means of the static weights [N],
        ``loads`` the posterior mean loads at the sample times, ``load_std`` their standard
        deviations [N] (of the interval loads, averaged like the loads: an upper bound of the
        average's), ``details`` with ``axle_weights_std_N``, ``gross_weight_std_N``, the fitted
        ``lfm_hyperparameters`` and their ``lfm_hyperparameter_se``, the fit's statuses, the
        log-likelihood, the augmented model's blocks.
    """
    t_start = time.perf_counter()
    settings = resolve("lfm", problem, settings, options)
    rm = record_model(problem, record, settings)
    model, stages, t, z, h = rm.model, rm.stages, rm.t, rm.z, rm.h
    details = rm.info(settings)
    g = model.moment_scale
    w_ls, res_std = constant_fit(model, stages, z)
    L0 = float(np.mean(np.abs(w_ls)))
    if not (math.isfinite(L0) and L0 > 0):
        L0 = float(np.abs(z).max() / g / stages.n_axles) or 1.0
    unit = g * L0
    k = stages.n_outputs
    if settings.sharing == "delayed":
        structure = delayed_structure(settings, stages, h, k)
    else:
        structure = LFMStructure(tuple(settings.components), stages.n_axles, k, settings.sharing == "shared",
                                 settings.sharing == "coupled")
    z_std = np.maximum(z.std(axis=0), 1e-300)
    lo, hi = parameter_bounds(settings, structure, z_std, L0, unit)
    noise_guess = np.clip(0.5 * res_std / unit, np.exp(lo[-k:]), np.exp(hi[-k:]))
    names = structure.names()
    t_fit = time.perf_counter()
    fallback = False
    statuses, se, cov, at_bound, iters = (), None, None, (), 0
    if settings.hyperparameters is not None:
        v = np.asarray(settings.hyperparameters, float)
        if v.size != structure.n_theta:
            raise ValueError(f"identification.lfm_hyperparameters: {structure.n_theta} values needed "
                             f"({', '.join(names)}), got {v.size}")
        scale = np.array([1.0 / L0 if n.endswith(("sigma_n", "gain_n")) else 1.0 for n in names[:-k]]
                         + [1.0 / unit] * k)
        signed = np.asarray(structure.signed())
        if np.any((v <= 0) & ~signed):
            raise ValueError(f"identification.lfm_hyperparameters: {', '.join(n for n, x, sg in zip(names, v, signed) if x <= 0 and not sg)} "
                             f"must be positive, got {shown(v.tolist())}")
        theta = np.where(signed, v * scale / structure.signed_unit, np.log(np.where(signed, 1.0, v * scale)))
        rule = "given"
        ll_int = None
    else:
        graph = graph_for(structure, stages, h, hi)
        Fpart = np.column_stack(stages.F_blocks) if stages.F_blocks is not None else stages.F
        p = graph.pack(Fpart, stages.Q / g, stages.G, stages.D / g, z / unit, settings.weight_prior_std / L0)
        starts = _starts(structure, lo, hi, noise_guess, settings.starts)
        if structure.coupled or structure.delayed:
            starts = _coupled_starts(settings, structure, stages, h, Fpart, g, z, unit, L0, z_std, noise_guess, lo, hi)
        result = fit(graph, p, starts, lo, hi)
        statuses, cov, at_bound, iters = result.statuses, result.covariance, result.at_bound, result.iterations
        if result.success:
            theta = result.theta
        else:
            # coupled: its start is the shared prior's maximum (a fitted prior), else the bounds' middle
            theta = starts[0] if (structure.coupled or structure.delayed) else _starts(structure, lo, hi, noise_guess, 1)[0]
            fallback = True
        ll_int = result.loglik
        rule = "maximum likelihood"
    fit_time = time.perf_counter() - t_fit
    values = structure.values(np.asarray(theta, float))
    priors, noise_std = priors_from_values(structure, values, L0, unit)
    am = augmented_model(stages, h, priors, noise_std, settings.weight_prior_std, g, L0)
    t_smooth = time.perf_counter()
    f = KS.kalman_filter(am.A, am.C, am.Qp, am.R, z / unit, am.x0, am.P0)
    xs, Ps = KS.smoother(am.A, am.C, f)
    smooth_time = time.perf_counter() - t_smooth
    P = np.einsum("jan,jn->ja", am.load_rows, xs) * L0
    var = np.einsum("jan,jnm,jam->ja", am.load_rows, Ps, am.load_rows) * L0**2
    P = np.where(stages.active, P, np.nan)
    sd = np.where(stages.active, np.sqrt(np.maximum(var, 0.0)), np.nan)
    wi = am.weight_index
    weights = xs[0, wi] * L0
    wcov = Ps[0][np.ix_(wi, wi)] * L0**2
    fitted = np.einsum("jkn,jn->jk", am.C, xs) * unit
    phys = physical_values(names, values, L0, unit)
    details.update({
        "axle_weights_std_N": np.sqrt(np.diag(wcov)).tolist(),
        "gross_weight_std_N": float(math.sqrt(max(wcov.sum(), 0.0))),
        "axle_weights_covariance_N2": wcov.tolist(),
        "lfm_hyperparameter_names": names,
        "lfm_hyperparameters": phys.tolist(),
        "lfm_hyperparameter_se": (None if cov is None else (np.where(structure.signed(), structure.signed_unit * physical_values(
            names, np.ones_like(phys), L0, unit), phys) * np.sqrt(np.diag(cov))).tolist()),
        "lfm_hyperparameters_at_bound": [n for n, b in zip(names, at_bound) if b],
        "lfm_hyperparameter_bound_sides": [("lower" if th - a < b - th else "upper")
                                           for th, a, b, hit in zip(theta, lo, hi, at_bound) if hit],
        "lfm_hyperparameter_rule": rule,
        "lfm_fit_statuses": list(statuses),
        "lfm_fit_iterations": int(iters),
        "lfm_fit_fallback": bool(fallback),
        "lfm_fit_time_s": fit_time,
        "lfm_smoother_time_s": smooth_time,
        "lfm_log_likelihood": log_likelihood_physical(f.loglik, am, z.size),
        "lfm_load_scale_N": L0,
        "lfm_state_blocks": am.blocks(),
        "lfm_components": list(structure.kinds),
        "lfm_sharing": settings.sharing,
        **({"lfm_axle_delays_s": list(structure.delays), "lfm_road_components": list(structure.road)}
           if structure.delayed else {}),
        "samples_on_span": stages.active.sum(axis=0).tolist(),
    })
    status = "fallback" if fallback else ("given" if rule == "given" else "Solve_Succeeded")
    report = SolverReport(name="kalman-rts" if rule == "given" else "ipopt+kalman-rts", status=status,
                          success=True, iterations=int(iters), time_s=fit_time + smooth_time)
    return Estimate(method="lfm", axle_weights=weights, solver_report=report,
                    time_s=time.perf_counter() - t_start, t=t, loads=loads_at_samples(P, stages.active),
                    interval_loads=P, fitted_moments=fitted, details=details,
                    load_std=loads_at_samples(sd, stages.active))


def physical_values(names, values, L0, unit) -> np.ndarray:
    """The hyperparameters in physical units (sigma [N], noise [N m]) from the internal ones."""
    out = np.asarray(values, float).copy()
    for i, n in enumerate(names):
        if n.endswith(("sigma_n", "gain_n")):
            out[i] *= L0
        elif n.endswith("noise_std_Nm"):
            out[i] *= unit
    return out
