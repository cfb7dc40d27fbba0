"""Scoring an estimate against a truth: the accuracy measures of the chapter (Eqs. 3.86-3.88).

One place for ``bwim identify --truth`` and ``bwim study``: the true axle weights of a problem
(:func:`true_axle_weights`), the load error of Eq. 3.86 on the estimate's times
(:func:`estimate_load_errors`), the weight error of Eq. 3.88 per axle and gross
(:func:`weight_error_percent`) and per axle group or vehicle (:func:`group_error_percent`,
:func:`group_report`).
"""
from __future__ import annotations

import numpy as np


def load_error_percent(identified, true) -> np.ndarray:
    """||P_hat_i - P_i|| / ||P_i|| * 100 per axle (Eq. 3.86); arrays (n_t, n_axles).

    Samples where either series is NaN (axle off the span) are left out.
    """
    identified = np.asarray(identified, dtype=float)
    true = np.asarray(true, dtype=float)
    if identified.shape != true.shape:
        raise ValueError(f"load_error_percent: shapes differ, {identified.shape} and {true.shape}")
    if identified.ndim == 1:
        identified, true = identified[:, None], true[:, None]
    out = np.empty(true.shape[1])
    for i in range(true.shape[1]):
        ok = np.isfinite(identified[:, i]) & np.isfinite(true[:, i])
        out[i] = 100.0 * np.linalg.norm(identified[ok, i] - true[ok, i]) / np.linalg.norm(true[ok, i])
    return out


def weight_error_percent(estimated, true) -> np.ndarray:
    """(N_hat - N) / N * 100 for each axle and, last, for the gross weight (Eq. 3.88)."""
    estimated = np.asarray(estimated, dtype=float)
    true = np.asarray(true, dtype=float)
    if estimated.shape != true.shape:
        raise ValueError(f"weight_error_percent: {estimated.size} estimated and {true.size} true weights")
    axles = 100.0 * (estimated - true) / true
    gross = 100.0 * (estimated.sum() - true.sum()) / true.sum()
    return np.append(axles, gross)


def true_axle_weights(problem, truth) -> tuple[np.ndarray, str]:
    """The static axle weights to score against [N], and where they came from.

    The problem's half-car (Eq. 3.43) or prescribed forces give them exactly.  A problem with
    only the axle geometry takes the time average of each truth force ``P_i`` while axle ``i`` is
    on the span (as Eq. 3.87 averages identified loads).
    """
    static = problem.static_axle_loads
    if static is not None:
        return np.asarray(static, dtype=float), "problem (static axle loads)"
    x, p = truth.axle_positions, truth.axle_forces
    on = (x >= 0) & (x <= problem.bridge.span)
    if not np.all(on.any(axis=0)):
        raise ValueError("truth file: an axle is never on the span, its weight cannot be averaged")
    return np.array([p[on[:, i], i].mean() for i in range(p.shape[1])]), "truth file (mean P_i on the span)"


def on_times(t_from, values, t_to):
    """``values`` (n, m) sampled at ``t_from`` interpolated at ``t_to`` (unchanged if equal)."""
    if t_from.shape == t_to.shape and np.array_equal(t_from, t_to):
        return values
    return np.column_stack([np.interp(t_to, t_from, values[:, j]) for j in range(values.shape[1])])


def check_truth_covers(truth, t) -> None:
    """Raise ValueError unless the truth record's times span ``t`` [s] (one sample interval of
    slack at each end): scoring outside them would compare against flat-extrapolated values.
    The error names the truth file (``truth.info["source"]``) and both ranges."""
    from bwim.validation import covers_interval

    t = np.asarray(t, dtype=float)
    tt = np.asarray(truth.t, dtype=float)
    if tt.size >= 2 and t.size and covers_interval(tt, float(t[0]), float(t[-1])):
        return
    source = (truth.info or {}).get("source")
    label = f"truth file {source}" if source else "truth record"
    span = f"t = {tt[0]:g}..{tt[-1]:g} s" if tt.size else "no samples"
    raise ValueError(f"{label} covers {span} but the record to score covers t = {t[0]:g}..{t[-1]:g} s: "
                     f"the truth must cover the whole record (is it the truth of this run?)")


def estimate_load_errors(estimate, truth) -> np.ndarray | None:
    """Eq. 3.86 of an estimate's loads against a truth record's axle forces, per axle [%].

    The true forces are interpolated at the estimate's times, which the truth must cover
    (:func:`check_truth_covers`); samples where the estimate has no load (axle off the span) are
    left out.  None when the method identifies no loads.
    """
    if estimate.loads is None or estimate.t is None:
        return None
    check_truth_covers(truth, estimate.t)
    true_p = on_times(truth.t, truth.axle_forces, np.asarray(estimate.t))
    loads = np.asarray(estimate.loads, dtype=float)
    true_p = np.where(np.isfinite(loads), true_p, np.nan)
    return load_error_percent(loads, true_p)


def group_error_percent(estimated, true, groups) -> np.ndarray:
    """Eq. 3.88 applied to the sums of the axle weights in each group (tandem, tridem, or the
    axles of one vehicle for its gross weight) [%]."""
    from bwim.axle_groups import group_weights

    true_g = group_weights(true, groups)
    return 100 * (group_weights(estimated, groups) - true_g) / true_g


def group_report(problem, estimate, true_weights=None) -> dict:
    """Axle groups (tandem, tridem) of the event with their weights [N], whether their single
    axles are separable (Method I: from the estimates' error correlation; unknown otherwise) and,
    with the true weights, the group errors (Eq. 3.88 applied to the group sums)."""
    from bwim.axle_groups import axle_groups, group_separable, group_weights, vehicle_axles

    groups = axle_groups(problem)
    vehicles = vehicle_axles(problem)
    out = {"axle_groups": [[i + 1 for i in g] for g in groups],
           "group_weights_N": group_weights(estimate.axle_weights, groups).tolist(),
           "vehicle_gross_weights_N": group_weights(estimate.axle_weights, vehicles).tolist()}
    corr = (estimate.info or {}).get("weight_correlation")
    out["group_axles_separable"] = (group_separable(corr, groups) if corr is not None
                                    else [True if len(g) == 1 else None for g in groups])
    if true_weights is not None:
        out["group_errors_percent"] = group_error_percent(estimate.axle_weights, true_weights,
                                                          groups).tolist()
        out["vehicle_gross_errors_percent"] = group_error_percent(estimate.axle_weights, true_weights,
                                                                  vehicles).tolist()
    return out
