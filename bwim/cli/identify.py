"""``bwim identify``: read a problem and a measurements file, identify, write the results.

Outputs in ``--out DIR``:

* ``summary.json``: ``method``, ``solver``, ``solver_status``, ``iterations``, ``time_s``,
  ``axle_weights_N`` (front first), ``gross_weight_N``; with ``--truth`` also
  ``true_axle_weights_N`` and ``weight_errors_percent`` (Eq. 3.88: one per axle, then gross), and,
  for methods that identify loads, ``load_errors_percent`` (Eq. 3.86).  Every JSON-serialisable
  entry of the estimate's ``info`` is added (without overriding the keys above).
* ``fit.csv``: ``t``, the measured ``M_j`` and the fitted ``Mfit_j`` [N m].
* ``loads.csv``: ``t``, ``P_1..P_n`` [N], when the method identifies time-varying loads.

The same path as the Python API: :func:`bwim.io.read_measurements` then
:func:`bwim.api.identify`.  Only the options given on the command line are passed on, so each
method's own defaults (and the problem's ``[identification]`` table) apply otherwise.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

# command-line attribute -> estimator keyword; None values are not passed on
_OPTIONS = {"solver": "solver", "influence_lines": "influence_lines",
            "regularization": "regularization", "modes": "modes", "window": "window"}
_CORE_KEYS = ("method", "solver", "solver_status", "iterations", "time_s", "axle_weights_N",
              "gross_weight_N")


def estimator_options(args) -> dict:
    """The estimator keywords given on the command line (absent or None ones left out).

    ``--lambda`` is passed as a float when it is a number, else as the string (``gcv``, ...).
    """
    out = {}
    for attr, key in _OPTIONS.items():
        value = getattr(args, attr, None)
        if value is None:
            continue
        if key == "regularization" and isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                pass
        out[key] = value
    return out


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


def _jsonable(value):
    """``value`` as plain JSON types, or raise TypeError."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    elif isinstance(value, np.generic):
        value = value.item()
    elif isinstance(value, Path):
        value = str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    json.dumps(value, allow_nan=False)
    return value


def summary_dict(estimate, extra: dict | None = None) -> dict:
    """summary.json's content: the core keys, ``extra``, then the serialisable ``info`` entries."""
    out = {"method": estimate.method, "solver": estimate.solver,
           "solver_status": estimate.solver_status, "iterations": int(estimate.iterations),
           "time_s": float(estimate.time_s),
           "axle_weights_N": np.asarray(estimate.axle_weights, dtype=float).tolist(),
           "gross_weight_N": estimate.gross_weight}
    out.update(extra or {})
    for key, value in (estimate.info or {}).items():
        if key in out:
            continue
        try:
            out[str(key)] = _jsonable(value)
        except (TypeError, ValueError):
            pass  # not serialisable (a Function, an object): left out of the summary
    return out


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
        true_g = group_weights(true_weights, groups)
        out["group_errors_percent"] = (100 * (np.asarray(out["group_weights_N"]) - true_g)
                                       / true_g).tolist()
        true_v = group_weights(true_weights, vehicles)
        out["vehicle_gross_errors_percent"] = (
            100 * (np.asarray(out["vehicle_gross_weights_N"]) - true_v) / true_v).tolist()
    return out


def _on_times(t_from, values, t_to):
    """``values`` (n, m) sampled at ``t_from`` interpolated at ``t_to`` (unchanged if equal)."""
    if t_from.shape == t_to.shape and np.array_equal(t_from, t_to):
        return values
    return np.column_stack([np.interp(t_to, t_from, values[:, j]) for j in range(values.shape[1])])


from bwim.axle_groups import SEPARABLE_CORRELATION  # noqa: E402


def run_identify(args) -> int:
    """Run ``bwim identify`` for parsed ``args`` (see :func:`bwim.cli.build_parser`); returns 0."""
    from bwim import api
    from bwim.io import write_csv
    from bwim.io import read_measurements, read_truth
    from bwim.scoring import load_error_percent, weight_error_percent
    from bwim.problem import load_problem

    problem = load_problem(args.problem)
    record = read_measurements(args.measurements, problem)
    truth = read_truth(args.truth, problem) if getattr(args, "truth", None) else None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    estimate = api.identify(problem, record, method=args.method, **estimator_options(args))

    extra = {"problem": str(args.problem), "measurements": str(args.measurements),
             "samples": record.n_samples, "sampling_rate_Hz": record.sampling_rate}
    if truth is not None:
        true_w, source = true_axle_weights(problem, truth)
        extra["true_axle_weights_N"] = true_w.tolist()
        extra["true_weights_from"] = source
        extra["weight_errors_percent"] = weight_error_percent(estimate.axle_weights, true_w).tolist()
        if estimate.loads is not None and estimate.t is not None:
            true_p = _on_times(truth.t, truth.axle_forces, np.asarray(estimate.t))
            loads = np.asarray(estimate.loads, dtype=float)
            true_p = np.where(np.isfinite(loads), true_p, np.nan)
            extra["load_errors_percent"] = load_error_percent(loads, true_p).tolist()
    extra.update(group_report(problem, estimate, true_w if truth is not None else None))
    summary = summary_dict(estimate, extra)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False))

    t = record.t if estimate.t is None else np.asarray(estimate.t)
    written = [out / "summary.json"]
    if estimate.fitted_moments is not None:
        measured = _on_times(record.t, record.measured_moments, t)
        fitted = np.asarray(estimate.fitted_moments, dtype=float)
        cols = {"t": t}
        cols.update({f"M_{j + 1}": measured[:, j] for j in range(measured.shape[1])})
        cols.update({f"Mfit_{j + 1}": fitted[:, j] for j in range(fitted.shape[1])})
        write_csv(out / "fit.csv", cols)
        written.append(out / "fit.csv")
    if estimate.loads is not None:
        loads = np.asarray(estimate.loads, dtype=float)
        cols = {"t": t}
        cols.update({f"P_{i + 1}": loads[:, i] for i in range(loads.shape[1])})
        write_csv(out / "loads.csv", cols)
        written.append(out / "loads.csv")
    if getattr(args, "plot", False) and estimate.fitted_moments is not None:
        written.append(_plot_fit(out / "fit.png", t, measured, fitted))
    if getattr(args, "plot", False):
        from bwim.plots import plot_estimate_extras   # loads vs truth, L-curve / GCV curve

        written += plot_estimate_extras(out, estimate, truth)

    weights = ", ".join(f"{w / 1e3:.2f}" for w in estimate.axle_weights)
    print(f"{estimate.method} ({estimate.solver}, {estimate.solver_status}, {estimate.iterations} "
          f"iterations, {estimate.time_s:.3f} s): axle weights [{weights}] kN, gross "
          f"{estimate.gross_weight / 1e3:.2f} kN; wrote {', '.join(str(p) for p in written)}")
    if truth is not None:
        errs = ", ".join(f"{e:+.2f}" for e in summary["weight_errors_percent"])
        print(f"weight errors (axles..., gross) [%]: {errs}")
    for g, sep in zip(summary["axle_groups"], summary["group_axles_separable"]):
        if len(g) > 1 and sep is False:
            print(f"axles {g} form a group whose single axles are not separable from this record "
                  f"(estimate correlation beyond {SEPARABLE_CORRELATION}): trust the group weight, "
                  f"not the single axles")
    return 0


def _plot_fit(path: Path, t, measured, fitted) -> Path:
    """Measured against fitted moments, one panel a sensor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = measured.shape[1]
    fig, axes = plt.subplots(k, 1, sharex=True, figsize=(7, 2.2 * k), squeeze=False)
    for j, ax in enumerate(axes[:, 0]):
        ax.plot(t, measured[:, j] / 1e3, lw=0.8, label="measured")
        ax.plot(t, fitted[:, j] / 1e3, lw=1.2, label="fitted")
        ax.set_ylabel(f"M_{j + 1} [kN m]")
    axes[0, 0].legend(loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
