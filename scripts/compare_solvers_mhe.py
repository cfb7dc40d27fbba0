"""The same MHE windows through each QP solver and Ipopt: agreement, time per window, real-time factor.

The record: ``problems/reference.toml`` sampled at 200 Hz (change with ``--road``, ``--speed``,
``--noise``, ``--rate``).  Lambda: DP+USC's GCV choice on the record (or ``--lam``).  For the full
FE model (120 states, all modes) and a truncated modal model (``--modes``, static correction on),
for every supported (solver, formulation) of :mod:`bwim.estimators.mhe`, without and with the
bound ``0 <= P``, it runs the moving-horizon estimator over the whole record (window ``--window``
samples, a solve every ``--step`` samples) and prints

* agreement: the largest difference of the emitted loads from the first configuration's of the
  same model and bounds (``--solvers`` order), relative to the largest load; and, without bounds,
  the last window's
  loads against the whole-record DP+USC solution (the exact arrival cost makes them equal);
* the build time (once per structure), the median and maximum time per window of the CasADi
  call (QP data + solve) and of the whole window (prior update + data + solve);
* the real-time factor: processing time of all windows / record duration (< 1: keeps up).

Timings are medians over the windows of one run after a warm-up run; the machine they ran on is
shared, so absolute numbers move by tens of percent between runs (ratios hold better).

Run:  /work/venv/bin/python scripts/compare_solvers_mhe.py [--modes 10] [--window 50] [--step 5]
      [--csv out/compare_solvers_mhe.csv]
"""
from __future__ import annotations

import argparse
import csv
import time
import tomllib
from pathlib import Path

import numpy as np

import bwim.api as api
from bwim.estimators import dp as D
from bwim.estimators import mhe as M
from bwim.problem import problem_from_dict
from bwim.model.statespace import model_for_problem, record_stages

ROOT = Path(__file__).resolve().parent.parent


def reference_record(args):
    path = Path(args.problem)
    data = tomllib.loads(path.read_text())
    data.setdefault("measurement", {}).update({"sampling_rate": args.rate, "noise_level": args.noise})
    if args.road:
        data.setdefault("road", {})["profile"] = args.road
    if args.speed:
        data["vehicle"]["speed"] = args.speed
    problem = problem_from_dict(data, source=path)
    return problem, api.simulate(problem)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default=str(ROOT / "problems" / "reference.toml"))
    ap.add_argument("--road", default=None, help="road profile (default: the file's)")
    ap.add_argument("--speed", type=float, default=None)
    ap.add_argument("--rate", type=float, default=200.0, help="sampling rate [Hz]")
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--modes", type=int, default=10, help="the truncated model's modes")
    ap.add_argument("--window", type=int, default=50, help="samples per window")
    ap.add_argument("--step", type=int, default=5, help="samples between window solves")
    ap.add_argument("--lam", type=float, default=None, help="lambda (default: DP+USC's GCV choice)")
    ap.add_argument("--solvers", default=",".join(M.SUPPORTED_SOLVERS),
                    help="comma-separated subset of the solvers")
    ap.add_argument("--no-bounds-only", action="store_true", help="skip the runs with 0 <= P")
    ap.add_argument("--csv", default=None, help="write the rows to this CSV file")
    args = ap.parse_args(argv)

    problem, record = reference_record(args)
    h = float(np.median(np.diff(record.t)))
    z = record.measured_moments
    duration = record.t.size * h
    t0 = time.perf_counter()
    usc_gcv = api.identify(problem, record, method="dp-usc", regularization=args.lam or "gcv")
    lam = usc_gcv.info["lambda"]
    print(f"record: {args.problem}, {args.rate:g} Hz, {record.t.size} samples ({duration:.3f} s), "
          f"speed {problem.passages[0].speed} m/s, road {problem.road.profile}, noise {args.noise:.0%}; "
          f"lambda {lam:.3g} ({'given' if args.lam else 'DP+USC GCV'}, {time.perf_counter() - t0:.1f} s); "
          f"window {args.window} samples ({args.window * h:.3f} s), step {args.step} "
          f"({args.step * h * 1e3:.0f} ms)\n")

    rows = []
    for modes in (0, args.modes):
        model = model_for_problem(problem, h, modes=modes, coordinates="modal")
        st = record_stages(problem, record, model)
        rho = model.load_penalty(lam)
        dp = D.TikhonovDP(st, rho, model.moment_scale)
        plain, _, _ = dp.solve(z)
        whole, _, _ = D.updated_static_component(dp, z, tolerance=1e-12, initial=plain)
        N, W = st.n_stages, args.window
        chosen = [s.strip() for s in args.solvers.split(",") if s.strip()]
        unknown = set(chosen) - set(M.SUPPORTED_SOLVERS)
        if unknown:
            raise SystemExit(f"--solvers: unknown {sorted(unknown)}; use {', '.join(M.SUPPORTED_SOLVERS)}")
        for bounded in (False,) if args.no_bounds_only else (False, True):
            first = None
            for solver in chosen:
                for form in M._SOLVER_FORMULATIONS[solver]:
                    kw = dict(step=args.step, solver=solver, formulation=form,
                              lower=0.0 if bounded else -np.inf)
                    est = M.MovingHorizonEstimator(st, rho, model.moment_scale, W, **kw)
                    tb = time.perf_counter()
                    try:
                        est.run(z)                          # warm-up: builds (once per structure)
                        build = time.perf_counter() - tb
                        res = est.run(z)
                    except Exception as exc:                # report and go on with the others
                        print(f"  modes {modes} {solver}/{form} bounded={bounded}: FAILED {exc}")
                        continue
                    if first is None:
                        first = res.loads
                    agree = np.nanmax(np.abs(res.loads - first)) / np.nanmax(np.abs(first))
                    exact = (np.nanmax(np.abs(res.last_window_loads - whole[N - W:]))
                             / np.nanmax(np.abs(whole)) if not bounded else float("nan"))
                    row = {"states": st.n_states, "bounds": "0 <= P" if bounded else "none",
                           "solver": solver, "formulation": form,
                           "agreement": agree, "last_window_vs_dp_usc": exact,
                           "build_s": build - float(np.sum(res.window_times)),
                           "solve_median_ms": 1e3 * float(np.median(res.solve_times)),
                           "solve_max_ms": 1e3 * float(np.max(res.solve_times)),
                           "window_median_ms": 1e3 * float(np.median(res.window_times)),
                           "real_time_factor": float(np.sum(res.window_times)) / duration,
                           "windows": int(res.window_starts.size)}
                    rows.append(row)
    cols = ["states", "bounds", "solver", "formulation", "agreement", "last_window_vs_dp_usc",
            "build_s", "solve_median_ms", "solve_max_ms", "window_median_ms", "real_time_factor"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        cells = []
        for c in cols:
            v = r[c]
            if c in ("agreement", "last_window_vs_dp_usc"):
                cells.append("-" if not np.isfinite(v) else f"{v:.1e}")
            elif isinstance(v, float):
                cells.append(f"{v:.3g}" if c != "build_s" else f"{max(v, 0.0):.2f}")
            else:
                cells.append(str(v))
        print("| " + " | ".join(cells) + " |")
    if args.csv:
        Path(args.csv).parent.mkdir(parents=True, exist_ok=True)
        with open(args.csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        print(f"\nwrote {args.csv}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
