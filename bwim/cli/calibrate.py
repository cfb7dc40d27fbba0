"""``bwim calibrate PROBLEM.toml --runs RUNS.toml --out DIR [--plot]``.

Writes into the folder ``DIR``: ``IL.csv`` (``x, IL_1..IL_k``, readable by ``bwim identify
--influence-lines``), with ``--plot`` ``IL.png`` (calibrated against model lines), and last
``IL.json`` (the quality report: lambda, per-run residuals, the calibration trucks re-weighed by
Method I, and the difference from the model's line).  A rerun removes the previous run's files
first; each file is written atomically (:mod:`bwim.outputs`).  The algorithm is
:mod:`bwim.calibration`, the runs file :mod:`bwim.calibration_runs`.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

OUTPUTS = ("IL.csv", "IL.png", "IL.json")
"""The files ``bwim calibrate`` writes into ``--out`` (IL.png with ``--plot``)."""


def add_parser(sub) -> None:
    """The ``bwim calibrate`` subcommand and its arguments."""
    p = sub.add_parser("calibrate", help="calibrate influence lines from runs of known trucks",
                       description="Calibrate each sensor's influence line from records of trucks "
                                   "of known axle weights (the matrix method).")
    p.add_argument("problem", help="problem file (TOML): bridge span, supports, sensors")
    p.add_argument("--runs", required=True, help="RUNS.toml: measurement file and truck per run")
    p.add_argument("--out", required=True,
                   help="output folder: IL.csv (x, IL_1..IL_k, for bwim identify "
                        "--influence-lines), IL.json (the report); a rerun replaces them")
    p.add_argument("--plot", action="store_true",
                   help="also write IL.png: calibrated against model lines (default: no figure)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``bwim calibrate`` for parsed ``args`` (see :func:`add_parser`); returns 0."""
    from bwim.calibration import line_error_percent, model_lines
    from bwim.calibration_runs import calibrate_runs_file
    from bwim.outputs import OutputFolder
    from bwim.io import write_text
    from bwim.problem import load_problem
    from bwim.validation import shorten

    if Path(args.out).suffix.lower() in (".csv", ".json", ".png"):
        parent = Path(args.out).parent
        raise ValueError(f"--out {shorten(args.out)}: --out is the output folder (IL.csv, IL.json "
                         f"and IL.png are written inside it); give {shorten(str(parent))}")
    out = OutputFolder(args.out, OUTPUTS, inputs=[args.problem, args.runs])
    problem = load_problem(args.problem)
    cal, runs = calibrate_runs_file(problem, args.runs)
    quantity = cal.quantity

    csv_path, json_path = out.file("IL.csv"), out.file("IL.json")
    report = {"problem": str(args.problem), "runs_file": str(args.runs),
              "influence_lines_csv": str(csv_path)}
    report.update(cal.report())
    fe, cf = model_lines(problem)
    if quantity == "moment":
        report["difference_from_fe_line_percent_of_peak"] = line_error_percent(cal, fe).tolist()
        report["difference_from_closed_form_percent_of_peak"] = line_error_percent(cal, cf).tolist()
    else:
        x = cal.positions
        m, e = fe(x), cal.values
        # least-squares factor between the model's moment line and the strain line (Eq. 3.53)
        report["effective_EI_over_gamma_Nm"] = (np.sum(m * m, axis=0) / np.sum(m * e, axis=0)).tolist()
    text = json.dumps(report, indent=2, allow_nan=False)     # a bad value fails before any file
    written = [csv_path, json_path]
    out.create()
    with out.writing():
        cal.write_csv(csv_path)
        if getattr(args, "plot", False):
            from bwim.plots import plot_calibration

            written.append(plot_calibration(cal, problem, out.file("IL.png")))
        write_text(json_path, text)                       # last: the calibration is complete

    lam = ", ".join(f"{v:.3g}" for v in cal.regularization)
    print(f"calibrated {cal.values.shape[1]} line(s) on {cal.positions.size} nodes from "
          f"{len(runs)} run(s), lambda [{lam}] ({cal.regularization_method}); wrote "
          f"{', '.join(str(p) for p in written)}")
    for r in cal.runs:
        errs = ", ".join(f"{v:+.2f}" for v in r.weight_errors_percent)
        print(f"  {r.name}: residual {', '.join(f'{v:.2f}' for v in r.relative_residual_percent)} %; "
              f"re-weighed errors (axles..., gross) [%]: {errs}")
    return 0
