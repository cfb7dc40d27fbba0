"""``bwim weigh PROBLEM --measurements REC.csv|FOLDER|GLOB --out DIR [--method ...] [--truth
vehicles.csv] [--plot] [--scheduler ADDR] [--processes N]``: the traffic log of a record.

The problem needs only ``[bridge]``, ``[sensors]`` (``positions``: every gauge in the order of the
``M_j`` columns; ``axle_detectors``) and ``[measurement]``; a vehicle table, if any, is ignored
(a note says so).  The vehicles are found and weighed by :func:`bwim.weighing.weigh_files`.
Outputs in ``--out DIR``:

* ``vehicles.csv``: the traffic log, one row a vehicle, exactly the columns ``vehicle,
  entry_time_s, speed_m_s, axles, gross_weight_N, axle_weight_1_N..axle_weight_K_N,
  spacing_1_m..spacing_{K-1}_m, warnings`` (SI units; K the most axles in the log, empty cells
  where a vehicle has fewer; ``warnings`` the "|"-joined flag codes, empty when clean);
* ``events/NNNN/summary.json`` (and ``fit.png`` with ``--plot``): one folder an event, numbered
  over all files; ``events.csv``: event, file, the event's number in its file, start, end [s],
  vehicles;
* ``report.md`` with ``distributions.png`` (gross weights, axle loads, speeds) and, with
  ``--truth``, the matched errors and the COST 323 classes (:mod:`bwim.weigh_report`);
* ``parts/``: each file's result, which a rerun reuses (``weigh.lock`` while running).

A record with no vehicle gives a log with the header only, says so, exit 0.  A gap in time or a
change of the sample step is refused naming the time; gauge columns other than ``[sensors]
positions``: one line, exit 2.  Ctrl-C keeps the files finished so far (exit 130).
"""
from __future__ import annotations

import os
from pathlib import Path
import sys


LARGE_RECORD_BYTES = 20_000_000
"""A record file larger than this (about 6 minutes of five gauges at 200 Hz) is weighed by worker
processes by default: starting them costs a few seconds, a long record's events then use every core."""


def default_processes(files) -> int:
    """Worker processes when ``--processes`` is not given: the CPU count for several files or one
    over :data:`LARGE_RECORD_BYTES`, else 0 (this process)."""
    if len(files) > 1 or any(Path(f).stat().st_size > LARGE_RECORD_BYTES for f in files):
        return os.cpu_count() or 1
    return 0


def add_parser(sub) -> None:
    """The ``bwim weigh`` subcommand and its arguments."""
    from bwim.weighing import WEIGH_METHODS

    p = sub.add_parser("weigh", help="find and weigh every vehicle of a record: the traffic log",
                       description="Find the vehicles in a record (events, axles, speeds, spacings) "
                                   "and weigh them: vehicles.csv, one row a vehicle.")
    p.add_argument("problem", help="problem file (TOML): [bridge], [sensors], [measurement]")
    p.add_argument("--measurements", required=True,
                   help="a CSV t, M_1..M_k, a folder of them or a glob pattern (quoted)")
    p.add_argument("--out", required=True, help="output folder (a rerun reuses the files done)")
    p.add_argument("--method", default="static", choices=WEIGH_METHODS,
                   help="static: Method I on the found geometry (default); dp-usc, mhe, dp, lfm: "
                        "Method II on it")
    p.add_argument("--geometry", default="detection", choices=("detection", "nlp"),
                   help="detection: the detection's geometry as found (default); nlp: the joint "
                        "geometry-and-weight NLP from the detection's estimate (better counts and "
                        "speeds where vehicles are well apart)")
    p.add_argument("--truth", default=None, help="vehicles.csv of the simulator, for the errors")
    p.add_argument("--plot", action="store_true", help="also fit.png per event")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address, tcp://host:port")
    p.add_argument("--processes", type=int, default=None,
                   help="local worker processes (default: the CPU count for several files or a "
                        f"file over {LARGE_RECORD_BYTES // 10**6} MB, else 0 = this process)")
    p.add_argument("--influence-lines", default=None,
                   help="fe (default), closed-form or a CSV x, IL_1..IL_k")
    p.add_argument("--lambda", dest="regularization", default=None, help="Method II: lambda or a rule")
    p.set_defaults(func=run)


def _write_events(out: Path, log) -> None:
    """``events/NNNN/summary.json`` (and fit.png) and ``events.csv``, fresh each run."""
    import json
    import shutil

    from bwim.io import write_text

    events = out / "events"
    if events.exists():
        shutil.rmtree(events)
    lines = ["event,file,file_event,start_s,end_s,vehicles"]
    for s in log.events:
        d = events / f"{s['event']:04d}"
        d.mkdir(parents=True)
        plot_from = s.pop("_plot_from", None)
        write_text(d / "summary.json", json.dumps(s, indent=2))
        if plot_from and Path(plot_from).is_file():
            shutil.copyfile(plot_from, d / "fit.png")
        lines.append(f"{s['event']},{s['source']},{s.get('file_event', s['event'])},{s['start_s']!r},"
                     f"{s['end_s']!r},{s['vehicles']}")
    write_text(out / "events.csv", "\n".join(lines) + "\n")


def run(args) -> int:
    """Run ``bwim weigh`` for parsed ``args`` (see :func:`add_parser`); 0, or 130 when interrupted."""
    from bwim.cli.identify import estimator_options
    from bwim.problem import load_problem
    from bwim.progress import Progress
    from bwim.studies.workers import interruptible
    from bwim.traffic import read_vehicles
    from bwim.weigh_report import write_report
    from bwim.weighing import check_method_options, measurement_files, weigh_files

    problem = load_problem(args.problem)
    options = estimator_options(args)
    if options.get("regularization") is not None and args.method in ("static",):
        raise ValueError(f"--lambda does not apply to --method {args.method}")
    check_method_options(problem, args.method, options, args.geometry)
    files = measurement_files(args.measurements)
    truth = read_vehicles(args.truth) if args.truth else None
    if args.processes is not None and args.processes < 0:
        raise ValueError(f"--processes must be a non-negative integer, got {args.processes}")
    processes = args.processes if args.processes is not None else default_processes(files)
    out = Path(args.out)
    if not problem.weighing_only:
        print(f"weigh: note: {Path(args.problem).name} has a vehicle table; it is ignored (the "
              f"vehicles are found in the record)")
    try:
        with interruptible():
            run_ = weigh_files(problem, files, out, method=args.method, processes=processes,
                               scheduler=args.scheduler, plot=args.plot, geometry=args.geometry,
                               progress=Progress("weigh", final=True), **options)
    except KeyboardInterrupt:
        print(f"\nweigh: interrupted; the files finished so far are kept in {out / 'parts'}: run the "
              f"same command again to weigh only the rest", file=sys.stderr)
        return 130
    log = run_.log
    log.to_csv(out / "vehicles.csv")
    _write_events(out, log)
    report, classes = write_report(out, log, run_, truth)
    where = f"{len(files)} file(s)" if len(files) > 1 else str(files[0])
    if not len(log):
        print(f"weigh: no vehicle found in {where} ({len(log.events)} event(s)): wrote an empty log "
              f"{out / 'vehicles.csv'} (header only)")
    else:
        flagged = sum(bool(r.warnings) for r in log)
        print(f"weigh: {len(log)} vehicles in {len(log.events)} events of {where} ({args.method}; "
              f"{len(run_.computed)} file(s) weighed, {len(run_.reused)} reused, {run_.wall_time_s:.1f} s)"
              f"{f'; {flagged} flagged' if flagged else ''}; wrote {out / 'vehicles.csv'}, {report}")
    if classes:
        print("COST 323 classes against the truth: " + ", ".join(f"{k} {v}" for k, v in classes.items()))
    return 0
