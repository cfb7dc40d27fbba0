"""``bwim study STUDY.toml [--out DIR] [--scheduler ADDR] [--workers N] [--limit N]``.

Runs the rows of the study (:mod:`bwim.studies.study`, where the study file is described) that
are not yet in ``DIR/results.csv``, writes ``report.md`` and prints the COST 323 classes.  The
methods' options and the scenarios to run (the first ``--limit``) are checked before any work (a
bad one: one line, exit 2).  An interrupted run (Ctrl-C, SIGTERM) stops its workers, keeps the rows
written so far and exits with 130; a killed one leaves no worker behind.  A second run into the
same ``DIR`` while one runs is refused (``DIR/study.lock`` holds the owner's process id).
"""
from __future__ import annotations

from pathlib import Path
import sys


def add_parser(sub) -> None:
    """The ``bwim study`` subcommand and its arguments."""
    p = sub.add_parser("study", help="run a grid or a random population of scenarios (bwim.studies.study)")
    p.add_argument("study", help="study file (TOML)")
    p.add_argument("--out", default=None, help="output folder (default out/<study name>)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address, tcp://host:port")
    p.add_argument("--workers", type=int, default=None,
                   help="local worker processes (default: the CPU count; 0: in this process)")
    p.add_argument("--limit", type=int, default=None, help="run only the first N scenarios")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``bwim study`` for parsed ``args`` (see :func:`add_parser`); returns 0, or 130 when
    interrupted."""
    from bwim.studies.study import RESULTS_FILE, load_study, run_study
    from bwim.studies.workers import interruptible

    study = out = None
    try:
        with interruptible():            # SIGTERM as Ctrl-C, raised where CasADi is not running
            study = load_study(args.study)
            out = Path(args.out or Path("out") / study.name)
            result = run_study(study, out, scheduler=args.scheduler, workers=args.workers, limit=args.limit)
    except KeyboardInterrupt:
        if study is None:
            print("\nstudy: interrupted while loading the study file; nothing was written", file=sys.stderr)
        else:
            print(f"\nstudy {study.name}: interrupted; the rows written so far are kept in "
                  f"{out / RESULTS_FILE}: run the same command again to compute only the rest",
                  file=sys.stderr)
        return 130
    print(f"study {study.name}: {result.computed} rows computed, {result.reused} already in "
          f"{result.out / RESULTS_FILE}, {result.wall_time_s:.1f} s on "
          f"{'a Dask cluster' if result.workers == 'dask' else f'{result.workers} worker process(es)'}")
    if result.classes:
        print(f"COST 323 classes ({study.test_conditions}, environment {study.environment}):")
        for label, cls in result.classes.items():
            print("  " + label + ": " + ", ".join(f"{k} {v}" for k, v in cls.items()))
    if result.report is not None:
        print(f"wrote {result.report}")
    return 0
