"""``bwim identify``: read a problem and a measurements file, identify, write the results.

Outputs in ``--out DIR``:

* ``summary.json``: :meth:`bwim.estimate.Estimate.to_dict` (``method``, ``solver``,
  ``solver_status``, ``solver_success``, ``iterations``, ``time_s``, ``axle_weights_N`` (front
  first), ``gross_weight_N``, then the estimate's reports and details), with the run's files;
  with ``--truth`` also ``true_axle_weights_N`` and ``weight_errors_percent`` (Eq. 3.88: one
  per axle, then gross), and, for methods that identify loads, ``load_errors_percent`` (Eq. 3.86).
* ``fit.csv``: ``t``, the measured ``M_j`` and the fitted ``Mfit_j`` [N m].
* ``loads.csv``: ``t``, ``P_1..P_n`` [N], when the method identifies time-varying loads.
* with ``--plot``: ``fit.png``, ``loads.png``, ``gcv.png`` or ``lcurve.png``.

A rerun removes the previous run's outputs first; each file is written atomically and
``summary.json`` last (:mod:`bwim.outputs`).  Long solves (GCV over the lambda grid, the
MHE's windows) report their progress on stderr (:class:`bwim.progress.Progress`).

The same path as the Python API: :func:`bwim.io.read_measurements` (the file) then
:func:`bwim.api.identify`, which checks the record against the problem
(:func:`bwim.record_checks.check_record`) and flags the result (:mod:`bwim.trust`): the printed
line says ``flagged: ...`` and each warning follows on its own line; ``summary.json`` has the
``warnings`` list (empty when nothing is wrong).  Exit codes: 0 success, 2 an error, 3 with
``--strict`` when the result is flagged (the outputs are written all the same).

Only the options given on the command line are passed on, so each method's own defaults (and the
problem's ``[identification]`` table) apply otherwise; they are resolved
(:func:`bwim.estimators.settings.settings_for`) before the measurements are read, so an option
that does not apply to the method is refused first.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

# command-line attribute -> settings field (bwim.estimators.settings); None values are not passed on
_OPTIONS = {"solver": "solver", "influence_lines": "influence_lines",
            "regularization": "regularization", "modes": "modes", "window": "window"}
_FLAGS = {"solver": "--solver", "influence_lines": "--influence-lines", "regularization": "--lambda",
          "modes": "--modes", "window": "--window"}


def check_flags(method: str, options: dict) -> None:
    """Refuse a command-line option that does not apply to ``method``, naming the flag (the
    settings' own error names the field, which the command line calls otherwise)."""
    from dataclasses import fields

    from bwim.estimators.settings import settings_class

    names = {f.name for f in fields(settings_class(method))}
    foreign = [_FLAGS[key] for key in options if key not in names]
    if foreign:
        usable = [flag for key, flag in _FLAGS.items() if key in names]
        raise ValueError(f"{', '.join(foreign)} {'does' if len(foreign) == 1 else 'do'} not apply to "
                         f"--method {method} (its options: {', '.join(usable) or 'none'})")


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


def summary_dict(estimate, extra: dict | None = None) -> dict:
    """summary.json's content: the estimate's core keys, ``extra``, then the rest of
    :meth:`~bwim.estimate.Estimate.to_dict` (which does not override ``extra``)."""
    from bwim.estimate import SUMMARY_KEYS

    full = estimate.to_dict()
    out = {k: full[k] for k in SUMMARY_KEYS}
    out.update(extra or {})
    for key, value in full.items():
        out.setdefault(key, value)
    return out


STRICT_EXIT_CODE = 3
"""``bwim identify --strict``'s exit code for a flagged result (2 is an error)."""


def add_parser(sub) -> None:
    """The ``bwim identify`` subcommand and its arguments."""
    from bwim.estimators.mhe import DEFAULT_WINDOW_MAX, DEFAULT_WINDOW_S
    from bwim.estimators.settings import (DEFAULT_LAMBDA_GRID, LAMBDA_RULES, MHE_DEFAULT_SOLVER,
                                          MHE_SOLVERS, STATIC_SOLVERS)

    p = sub.add_parser("identify", help="identify axle weights / loads from measured moments",
                       description="Identify the axle weights (and, by Method II, the time-varying "
                                   "axle loads) of the problem's vehicle from a measured record.")
    p.add_argument("problem", help="problem file (TOML)")
    p.add_argument("--measurements", required=True, help="CSV t, M_1..M_k (time [s], moments [N m])")
    p.add_argument("--method", default="static", choices=METHOD_CHOICES,
                   help="static: Method I, constant weights from influence lines (default); "
                        "dp: Method II, Tikhonov by dynamic programming; dp-usc: dp with the "
                        "updated static component; mhe: Method II as a moving-horizon estimator; "
                        "lfm: Method II with a dynamic-load prior learned from the record (latent "
                        "force model: Kalman smoother, hyperparameters by maximum likelihood, "
                        "standard deviations of every weight and load)")
    p.add_argument("--solver", default=None,
                   help=f"static: {' or '.join(STATIC_SOLVERS)} (default {STATIC_SOLVERS[0]}); "
                        f"mhe: {', '.join(MHE_SOLVERS)} (default {MHE_DEFAULT_SOLVER}); dp and "
                        f"dp-usc have no solver choice")
    p.add_argument("--truth", default=None, help="truth.csv from bwim simulate, for the errors")
    p.add_argument("--out", required=True,
                   help="output folder: summary.json, fit.csv, loads.csv (Method II), the PNGs "
                        "(a rerun replaces the previous run's files)")
    p.add_argument("--plot", action="store_true",
                   help="also write fit.png, loads.png and gcv.png / lcurve.png (default: none)")
    p.add_argument("--influence-lines", default=None,
                   help="static only: fe (the FE beam's lines, default), closed-form (Eq. 3.56, "
                        "simple supports) or a CSV x, IL_1..IL_k (e.g. from bwim calibrate)")
    lo, hi = DEFAULT_LAMBDA_GRID[0], DEFAULT_LAMBDA_GRID[-1]
    p.add_argument("--lambda", dest="regularization", default=None,
                   help=f"Method II: a positive number (the dimensionless lambda), or "
                        f"{' or '.join(LAMBDA_RULES)} to choose it over {len(DEFAULT_LAMBDA_GRID)} "
                        f"values {lo:g}..{hi:g} (default gcv)")
    p.add_argument("--modes", type=int, default=None,
                   help="Method II: modes kept in the model; 0 = all FE DOFs (default 0)")
    p.add_argument("--window", type=int, default=None,
                   help=f"mhe: samples per horizon, at least 2 (default {DEFAULT_WINDOW_S:g} s of "
                        f"samples, at most {DEFAULT_WINDOW_MAX})")
    p.add_argument("--strict", action="store_true",
                   help=f"exit with code {STRICT_EXIT_CODE} (after writing the outputs) when the result is "
                        f"flagged (summary.json warnings: a weight at a bound, <= 0 or implausible, a fit "
                        f"far off, no signal, lambda at a grid end, a record too sparse)")
    p.set_defaults(func=run)


METHOD_CHOICES = ("static", "dp", "dp-usc", "mhe", "lfm")

OUTPUTS = ("fit.csv", "loads.csv", "fit.png", "loads.png", "lcurve.png", "gcv.png", "summary.json")
"""The files ``bwim identify`` writes into ``--out`` (the PNGs with ``--plot``)."""


def run(args) -> int:
    """Run ``bwim identify`` for parsed ``args`` (see :func:`add_parser`); returns 0, or
    :data:`STRICT_EXIT_CODE` with ``--strict`` when the result is flagged."""
    from bwim import api
    from bwim.axle_groups import SEPARABLE_CORRELATION
    from bwim.outputs import OutputFolder
    from bwim.progress import Progress
    from bwim.progress import reporting
    from bwim.io import write_csv, write_text
    from bwim.io import read_measurements, read_truth
    from bwim.scoring import estimate_load_errors, group_report, on_times, true_axle_weights
    from bwim.scoring import check_truth_covers, weight_error_percent
    from bwim.problem import load_problem
    from bwim.estimators.preflight import check_method
    from bwim.estimators.settings import settings_for

    # the previous run's outputs go first: a rerun that fails leaves none of them behind
    out = OutputFolder(args.out, OUTPUTS, inputs=[args.problem, args.measurements,
                                                  getattr(args, "truth", None),
                                                  getattr(args, "influence_lines", None)])
    problem = load_problem(args.problem)
    found = None
    if not problem.geometry_from_record:
        problem.require_passages("identify")
    options = estimator_options(args)
    check_flags(args.method, options)
    if not problem.geometry_from_record:
        check_method(args.method, settings_for(args.method, problem, **options), problem)  # before any data
    record = read_measurements(args.measurements)   # checked against the problem by api.identify
    if problem.geometry_from_record:                 # an empty [vehicle]: bwim weigh's path, one vehicle
        from bwim.weighing import found_vehicle_problem

        problem, found = found_vehicle_problem(problem, record)
        check_method(args.method, settings_for(args.method, problem, **options), problem)
    truth = read_truth(args.truth, problem) if getattr(args, "truth", None) else None
    if truth is not None:
        check_truth_covers(truth, record.t)         # before the solve, not after it
    out.create()                                      # an unusable --out fails before the solve

    with reporting(Progress(args.method)):           # GCV's lambdas, the MHE's windows on stderr
        estimate = api.identify(problem, record, method=args.method, **options)

    extra = {"problem": str(args.problem), "measurements": str(args.measurements),
             "samples": record.n_samples, "sampling_rate_Hz": record.sampling_rate}
    if found is not None:
        extra["found_geometry"] = {"entry_time_s": found.entry_time_s, "speed_m_s": found.speed_m_s,
                                   "axles": found.axles, "spacings_m": list(found.spacings_m)}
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
    text = json.dumps(summary, indent=2, allow_nan=False)    # a bad value fails before any file

    t = record.t if estimate.t is None else np.asarray(estimate.t)
    written = [out.file("summary.json")]
    with out.writing():
        if estimate.fitted_moments is not None:
            measured = on_times(record.t, record.measured_moments, t)
            fitted = np.asarray(estimate.fitted_moments, dtype=float)
            cols = {"t": t}
            cols.update({f"M_{j + 1}": measured[:, j] for j in range(measured.shape[1])})
            cols.update({f"Mfit_{j + 1}": fitted[:, j] for j in range(fitted.shape[1])})
            write_csv(out.file("fit.csv"), cols)
            written.append(out.file("fit.csv"))
        if estimate.loads is not None:
            loads = np.asarray(estimate.loads, dtype=float)
            cols = {"t": t}
            cols.update({f"P_{i + 1}": loads[:, i] for i in range(loads.shape[1])})
            if estimate.load_std is not None:   # lfm: the posterior standard deviations [N]
                cols.update({f"P_{i + 1}_std": estimate.load_std[:, i] for i in range(loads.shape[1])})
            write_csv(out.file("loads.csv"), cols)
            written.append(out.file("loads.csv"))
        if getattr(args, "plot", False) and estimate.fitted_moments is not None:
            from bwim.plots import plot_fit

            written.append(plot_fit(out.file("fit.png"), t, measured, fitted))
        if getattr(args, "plot", False):
            from bwim.plots import plot_estimate_extras   # loads vs truth, L-curve / GCV curve

            written += plot_estimate_extras(out.path, estimate, truth)
        write_text(out.file("summary.json"), text)       # last: the run is complete

    weights = ", ".join(f"{w / 1e3:.2f}" for w in estimate.axle_weights)
    flagged = (f"; flagged: {', '.join(dict.fromkeys(w.code for w in estimate.warnings))}"
               if estimate.warnings else "")
    if found is not None:
        print(f"found in the record: {found.axles} axles, speed {found.speed_m_s:.3f} m/s, entry time "
              f"{found.entry_time_s:.4f} s, spacings {', '.join(f'{d:.3f}' for d in found.spacings_m)} m")
    print(f"{estimate.method} ({estimate.solver}, {estimate.solver_status}, {estimate.iterations} "
          f"iterations, {estimate.time_s:.3f} s): axle weights [{weights}] kN, gross "
          f"{estimate.gross_weight / 1e3:.2f} kN{flagged}; wrote {', '.join(str(p) for p in written)}")
    for w in estimate.warnings:
        print(f"warning: {w}")
    if truth is not None:
        errs = ", ".join(f"{e:+.2f}" for e in summary["weight_errors_percent"])
        print(f"weight errors (axles..., gross) [%]: {errs}")
    for g, sep in zip(summary["axle_groups"], summary["group_axles_separable"]):
        if len(g) > 1 and sep is False:
            print(f"axles {g} form a group whose single axles are not separable from this record "
                  f"(estimate correlation beyond {SEPARABLE_CORRELATION}): trust the group weight, "
                  f"not the single axles")
    return STRICT_EXIT_CODE if (estimate.warnings and getattr(args, "strict", False)) else 0
