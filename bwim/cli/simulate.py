"""``bwim simulate PROBLEM.toml --out DIR [--plot]``: simulate the crossing and its record.

Writes ``truth.csv`` (``t``, axle positions ``x_i``, axle forces ``P_i`` [N], moments ``M_j``
[N m]), ``measurements.csv`` (``t``, the measured ``M_j``), with ``--plot`` the figures of
:func:`bwim.plots.plot_record`, and last ``summary.json`` (:mod:`bwim.outputs`: a rerun
removes the previous run's files first, each file is written atomically).  A traffic problem
(``[traffic]``, :mod:`bwim.traffic`) is streamed to disk: ``measurements.csv``, ``truth.csv``
(``t`` and the noise-free ``M_j``), ``vehicles.csv`` (one row a vehicle) and ``summary.json``.
"""
from __future__ import annotations

import json
import sys
import time

import numpy as np

from bwim.outputs import OutputFolder
from bwim.progress import Progress

OUTPUTS = ("truth.csv", "measurements.csv", "vehicles.csv", "axle_forces.png", "moments.png",
           "summary.json")
"""The files ``bwim simulate`` writes into ``--out`` (the PNGs with ``--plot``)."""


def add_parser(sub) -> None:
    """The ``bwim simulate`` subcommand and its arguments."""
    p = sub.add_parser("simulate", help="simulate a vehicle crossing and its strain-gauge record",
                       description="Simulate the problem's crossing (the coupled vehicle-bridge "
                                   "system) and its gauge record with noise.")
    p.add_argument("problem", help="problem file (TOML)")
    p.add_argument("--out", required=True,
                   help="output folder: truth.csv, measurements.csv, summary.json (a rerun "
                        "replaces the previous run's files)")
    p.add_argument("--plot", action="store_true",
                   help="also write axle_forces.png and moments.png (default: no figures)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``bwim simulate`` for parsed ``args`` (see :func:`add_parser`); returns 0."""
    from bwim import api
    from bwim.io import write_csv, write_text
    from bwim.problem import load_problem

    out = OutputFolder(args.out, OUTPUTS, inputs=[args.problem])
    problem = load_problem(args.problem)
    problem.require_passages("simulate")
    if problem.traffic_record is not None:
        return _run_traffic(args, problem, out)
    t0 = time.perf_counter()
    record = api.simulate(problem, progress=Progress("simulate", final=True))
    run_time = time.perf_counter() - t0

    n_axles = record.axle_positions.shape[1]
    k = record.n_sensors
    truth = {"t": record.t}
    truth.update({f"x_{i + 1}": record.axle_positions[:, i] for i in range(n_axles)})
    truth.update({f"P_{i + 1}": record.axle_forces[:, i] for i in range(n_axles)})
    truth.update({f"M_{j + 1}": record.moments[:, j] for j in range(k)})
    meas = {"t": record.t}
    meas.update({f"M_{j + 1}": record.measured_moments[:, j] for j in range(k)})

    static = record.static_axle_loads
    peak = np.max(record.moments, axis=0)
    summary = {
        "problem": str(args.problem),
        "static_axle_loads_N": static.tolist(),
        "gross_weight_N": float(np.sum(static)),
        "axle_force_min_N": np.min(record.axle_forces, axis=0).tolist(),
        "axle_force_max_N": np.max(record.axle_forces, axis=0).tolist(),
        "sensor_positions_m": record.sensor_positions.tolist(),
        "peak_moments_Nm": peak.tolist(),
        "static_peak_moments_Nm": record.info["static_peak_moments"].tolist(),
        "dynamic_amplification": (peak / record.info["static_peak_moments"]).tolist(),
        "samples": record.n_samples,
        "sampling_rate_Hz": record.sampling_rate,
        "time_step_s": record.info["time_step"],
        "negative_axle_force": bool(np.any(record.axle_forces < 0)),
        "build_time_s": record.info["build_time"],
        "run_time_s": run_time,
    }
    text = json.dumps(summary, indent=2)
    out.create()
    with out.writing():
        write_csv(out.file("truth.csv"), truth)
        write_csv(out.file("measurements.csv"), meas)
        if args.plot:
            from bwim.plots import plot_record

            plot_record(record, out.path)
        write_text(out.file("summary.json"), text)        # last: the run is complete
    if summary["negative_axle_force"]:
        print("warning: an axle force went negative (the wheel would leave the road); the linear "
              "model reports it unclipped", file=sys.stderr)
    print(f"wrote {out.path / 'truth.csv'}, {out.path / 'measurements.csv'}, "
          f"{out.path / 'summary.json'} ({record.n_samples} samples, {run_time:.2f} s)")
    return 0


def _run_traffic(args, problem, out) -> int:
    """``bwim simulate`` of a traffic problem: streamed to disk (:func:`bwim.traffic.write_traffic_record`)."""
    from bwim.io import write_text
    from bwim.traffic import traffic_events, write_traffic_record

    if args.plot:
        raise ValueError("--plot: a traffic record has no figures yet; plot measurements.csv")
    n_events = len(traffic_events(problem))          # checks before the folder is made
    out.create()
    with out.writing():
        summary = write_traffic_record(problem, out.path, file=out.file,
                                       progress=Progress("simulate", final=True))
        summary = {"problem": str(args.problem), **summary}
        write_text(out.file("summary.json"), json.dumps(summary, indent=2))
    if summary["negative_axle_force"]:
        print("warning: an axle force went negative (the wheel would leave the road); the linear "
              "model reports it unclipped", file=sys.stderr)
    print(f"wrote {out.path / 'measurements.csv'}, {out.path / 'truth.csv'}, "
          f"{out.path / 'vehicles.csv'}, {out.path / 'summary.json'} ({summary['vehicles']} "
          f"vehicles in {n_events} events, {summary['samples']} samples, {summary['run_time_s']:.2f} s)")
    return 0
