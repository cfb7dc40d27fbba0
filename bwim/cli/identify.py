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


def add_parser(sub) -> None:
    """The ``bwim identify`` subcommand and its arguments."""
    p = sub.add_parser("identify", help="identify axle weights / loads from measured moments")
    p.add_argument("problem", help="problem file (TOML)")
    p.add_argument("--measurements", required=True, help="CSV t, M_1..M_k")
    p.add_argument("--method", default="static", choices=["static", "dp", "dp-usc", "mhe"])
    p.add_argument("--solver", default=None, help="solver name (method dependent)")
    p.add_argument("--truth", default=None, help="truth.csv from bwim simulate, for errors")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--plot", action="store_true", help="write PNG figures")
    p.add_argument("--influence-lines", default=None, help="CSV x, IL_1..IL_k (Method I)")
    p.add_argument("--lambda", dest="regularization", default=None,
                   help="regularisation: a number, gcv or lcurve (Method II)")
    p.add_argument("--modes", type=int, default=None, help="modes kept (Method II); 0 = all FE DOFs")
    p.add_argument("--window", type=int, default=None, help="samples per horizon (MHE)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``bwim identify`` for parsed ``args`` (see :func:`add_parser`); returns 0."""
    from bwim import api
    from bwim.axle_groups import SEPARABLE_CORRELATION
    from bwim.io import write_csv
    from bwim.io import read_measurements, read_truth
    from bwim.scoring import estimate_load_errors, group_report, on_times, true_axle_weights
    from bwim.scoring import weight_error_percent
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
        load_errors = estimate_load_errors(estimate, truth)
        if load_errors is not None:
            extra["load_errors_percent"] = load_errors.tolist()
    extra.update(group_report(problem, estimate, true_w if truth is not None else None))
    summary = summary_dict(estimate, extra)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False))

    t = record.t if estimate.t is None else np.asarray(estimate.t)
    written = [out / "summary.json"]
    if estimate.fitted_moments is not None:
        measured = on_times(record.t, record.measured_moments, t)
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
        from bwim.plots import plot_fit

        written.append(plot_fit(out / "fit.png", t, measured, fitted))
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
