"""``bwim explain PROBLEM.toml [--method M] [--measurements CSV] [--plot]``.

Prints the optimisation problem an estimator builds (:mod:`bwim.explanation`); with ``--plot`` also
writes its sparsity patterns as ``sparsity_<method>.png`` (:func:`bwim.plots.plot_sparsity`), atomically,
the previous run's PNG of the method removed first (:mod:`bwim.outputs`).
"""
from __future__ import annotations

from pathlib import Path
import sys


def add_parser(sub) -> None:
    """The ``bwim explain`` subcommand and its arguments."""
    p = sub.add_parser("explain", help="print the optimisation problem an estimator builds")
    p.add_argument("problem", help="problem file (TOML)")
    from bwim.cli.identify import METHOD_CHOICES
    from bwim.estimators.mhe import DEFAULT_WINDOW_MAX, DEFAULT_WINDOW_S
    from bwim.estimators.settings import MHE_DEFAULT_SOLVER, MHE_SOLVERS, STATIC_SOLVERS

    p.add_argument("--method", default="static", choices=METHOD_CHOICES + ("geometry",),
                   help="the estimator whose problem is shown: static (Method I, default), dp, "
                        "dp-usc, mhe (one window), lfm (the augmented model and the likelihood NLP) or "
                        "geometry (the joint geometry-and-weight NLP)")
    p.add_argument("--solver", default=None,
                   help=f"static: {' or '.join(STATIC_SOLVERS)} (default {STATIC_SOLVERS[0]}); "
                        f"mhe: {', '.join(MHE_SOLVERS)} (default {MHE_DEFAULT_SOLVER})")
    p.add_argument("--measurements", default=None,
                   help="CSV t, M_1..M_k (default: the problem simulated, or its time grid)")
    p.add_argument("--modes", type=int, default=None,
                   help="Method II: modes kept in the model; 0 = all FE DOFs (default 0)")
    p.add_argument("--window", type=int, default=None,
                   help=f"mhe: samples per horizon (default {DEFAULT_WINDOW_S:g} s of samples, at "
                        f"most {DEFAULT_WINDOW_MAX})")
    p.add_argument("--plot", action="store_true",
                   help="also write the sparsity patterns as sparsity_<method>.png (default: no figure)")
    p.add_argument("--out", default=None, help="folder for the PNG (default out/explain)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``bwim explain`` for parsed ``args`` (see :func:`add_parser`); returns 0."""
    from bwim.cli.identify import estimator_options
    from bwim.outputs import OutputFolder
    from bwim.estimators.settings import settings_for
    from bwim.explanation import explain, format_text, record_for
    from bwim.problem import load_problem

    name = f"sparsity_{args.method}.png"
    out = OutputFolder(args.out or Path("out") / "explain", (name,)) if args.plot else None
    problem = load_problem(args.problem)
    opts = estimator_options(args)              # the flags given, as for bwim identify
    if args.method == "geometry":
        if opts:
            raise ValueError(f"explain --method geometry takes none of {', '.join(sorted(opts))}")
    else:
        settings_for(args.method, problem, **opts)  # refuse one the method does not take, first
    record, how = record_for(problem, args.measurements)
    ex = explain(problem, record, args.method, how, **opts)
    sys.stdout.write(format_text(ex))
    if out is not None:
        from bwim.plots import plot_sparsity

        out.create()
        with out.writing():
            path = plot_sparsity(ex, out.file(name))      # atomically: no half-written PNG
        print(f"wrote {path}")
    return 0
