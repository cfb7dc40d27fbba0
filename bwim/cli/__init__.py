"""Command line: ``bwim simulate``, ``bwim identify``, ``bwim calibrate`` (also ``python -m bwim``)."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def _progress_printer(label: str):
    state = {"last": -1}

    def report(done: int, total: int):
        pct = int(100 * done / max(total, 1))
        if pct // 10 != state["last"] // 10 or done == total:
            state["last"] = pct
            print(f"\r{label}: {pct:3d} %", end="" if done < total else "\n", file=sys.stderr, flush=True)

    return report


def _cmd_simulate(args) -> int:
    from bwim import api
    from bwim.io import write_csv
    from bwim.problem import load_problem

    problem = load_problem(args.problem)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    record = api.simulate(problem, progress=_progress_printer("simulate"))
    run_time = time.perf_counter() - t0

    n_axles = record.axle_positions.shape[1]
    k = record.n_sensors
    truth = {"t": record.t}
    truth.update({f"x_{i + 1}": record.axle_positions[:, i] for i in range(n_axles)})
    truth.update({f"P_{i + 1}": record.axle_forces[:, i] for i in range(n_axles)})
    truth.update({f"M_{j + 1}": record.moments[:, j] for j in range(k)})
    write_csv(out / "truth.csv", truth)
    meas = {"t": record.t}
    meas.update({f"M_{j + 1}": record.measured_moments[:, j] for j in range(k)})
    write_csv(out / "measurements.csv", meas)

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
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if summary["negative_axle_force"]:
        print("warning: an axle force went negative (the wheel would leave the road); the linear "
              "model reports it unclipped", file=sys.stderr)
    if args.plot:
        from bwim.plots import plot_record

        plot_record(record, out)
    print(f"wrote {out / 'truth.csv'}, {out / 'measurements.csv'}, {out / 'summary.json'} "
          f"({record.n_samples} samples, {run_time:.2f} s)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bwim", description="Bridge weigh-in-motion on CasADi")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="simulate a vehicle crossing and its strain-gauge record")
    p.add_argument("problem", help="problem file (TOML)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--plot", action="store_true", help="write PNG figures")
    p.set_defaults(func=_cmd_simulate)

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
    p.set_defaults(func=_cmd_identify)

    p = sub.add_parser("calibrate", help="calibrate influence lines from runs of known trucks")
    p.add_argument("problem", help="problem file (TOML): bridge span, supports, sensors")
    p.add_argument("--runs", required=True, help="RUNS.toml: measurement file and truck per run")
    p.add_argument("--out", required=True, help="influence-line CSV x, IL_1..IL_k to write")
    p.add_argument("--plot", action="store_true", help="also write a PNG: calibrated vs model")
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("study", help="run a grid or a random population of scenarios (bwim.studies.study)")
    p.add_argument("study", help="study file (TOML)")
    p.add_argument("--out", default=None, help="output folder (default out/<study name>)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address, tcp://host:port")
    p.add_argument("--workers", type=int, default=None,
                   help="local worker processes (default: the CPU count; 0: in this process)")
    p.add_argument("--limit", type=int, default=None, help="run only the first N scenarios")
    p.set_defaults(func=_cmd_study)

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
    p.set_defaults(func=_cmd_explain)
    return parser


def _cmd_study(args) -> int:
    from bwim.studies.study import main as study_main

    return study_main(args)


def _cmd_explain(args) -> int:
    from bwim.explain import main as explain_main

    return explain_main(args)


def _cmd_calibrate(args) -> int:
    from bwim.calibration import run_calibrate

    return run_calibrate(args)


def _cmd_identify(args) -> int:
    from bwim.cli.identify import run_identify

    return run_identify(args)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"bwim {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
