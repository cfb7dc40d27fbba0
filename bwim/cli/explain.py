"""``bwim explain PROBLEM.toml [--method M] [--measurements CSV] [--plot]``.

Prints the optimisation problem an estimator builds (:mod:`bwim.explanation`); with ``--plot`` also
writes its sparsity patterns as ``sparsity_<method>.png`` (:func:`bwim.plots.plot_sparsity`).
"""
from __future__ import annotations

from pathlib import Path
import sys


def add_parser(sub) -> None:
    """The ``bwim explain`` subcommand and its arguments."""
    p = sub.add_parser("explain", help="print the optimisation problem an estimator builds")
    p.add_argument("problem", help="problem file (TOML)")
    p.add_argument("--method", default="static", choices=["static", "dp", "dp-usc", "mhe"])
    p.add_argument("--solver", default=None, help="solver name (method dependent)")
    p.add_argument("--measurements", default=None,
                   help="CSV t, M_1..M_k (default: the problem simulated, or its time grid)")
    p.add_argument("--modes", type=int, default=None, help="modes kept (Method II)")
    p.add_argument("--window", type=int, default=None, help="samples per horizon (MHE)")
    p.add_argument("--plot", action="store_true", help="write the sparsity patterns as a PNG")
    p.add_argument("--out", default=None, help="folder for the PNG (default out/explain)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``bwim explain`` for parsed ``args`` (see :func:`add_parser`); returns 0."""
    from bwim.cli.identify import estimator_options
    from bwim.estimators.settings import settings_for
    from bwim.explanation import explain, format_text, record_for
    from bwim.problem import load_problem

    problem = load_problem(args.problem)
    opts = estimator_options(args)              # the flags given, as for bwim identify
    settings_for(args.method, problem, **opts)  # refuse one the method does not take, first
    record, how = record_for(problem, args.measurements)
    ex = explain(problem, record, args.method, how, **opts)
    sys.stdout.write(format_text(ex))
    if args.plot:
        out = Path(args.out or Path("out") / "explain")
        out.mkdir(parents=True, exist_ok=True)
        from bwim.plots import plot_sparsity

        path = plot_sparsity(ex, out / f"sparsity_{args.method}.png")
        print(f"wrote {path}")
    return 0
