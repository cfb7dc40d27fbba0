"""Median time of Method II (DP, DP+USC) on the reference record against the dense solve.

The record: ``problems/reference.toml`` with an ISO-A road at 20 m/s, 5 % noise, sampled at
200 Hz (Method II's accuracy case); change it with ``--road``, ``--speed``, ``--rate``.
For the full FE model (all DOFs, as nodal [R; R'] with a dense F and as all n_dof modes with F in
diagonal blocks: the same model, the DP's default) and the truncated modal model (``--modes``,
static correction on) it prints the median wall time over ``--repeat`` runs of

* DP: the backward Riccati recursion and one solve at a fixed lambda (Eqs. 3.82-3.85),
* DP+USC: the same plus Figure 3.7's iterations,
* DP+USC with the lambda chosen by GCV over the default grid (25 lambdas), end to end
  (``identify_dp``; the median of ``--repeat`` runs on the Gram path, one run above
  ``GRAM_GRID_MAX_BYTES``), against the previous path in the same run (one DP per
  lambda by ``evaluate_lambda``, then Figure 3.7 recomputing steps 3-5 at every iteration),
  with the largest relative difference of the GCV values, norms and traces and of the loads,
* the dense route: building the stacked system Phi (N k x N a) and solving the same
  regularised least squares by ``numpy.linalg.lstsq``,

and the accuracy: the DP's loads against the dense solution, and the load (Eq. 3.86) and weight
(Eq. 3.88) errors against the truth.

Run:  /work/venv/bin/python scripts/benchmark_dp.py [--modes 10] [--repeat 5]
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
import tomllib
from pathlib import Path

import numpy as np

import bwim.api as api
from bwim.estimators import dp as D
from bwim.scoring import load_error_percent
from bwim.problem import problem_from_dict
from bwim.model.statespace import loads_at_samples, model_for_problem, record_stages

ROOT = Path(__file__).resolve().parent.parent


def median_time(func, repeat):
    times = []
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = func()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def previous_path(model, st, z, grid):
    """DP+USC with GCV by the previous path: one DP per lambda, USC steps 3-5 at every iteration."""
    points = [D.evaluate_lambda(model, st, z, lam, usc_fixed_point=True) for lam in grid]
    lam = points[int(np.argmin([p.gcv for p in points]))].lam
    dp = D.TikhonovDP(st, model.load_penalty(lam), model.moment_scale)
    act = st.active
    loads = dp.solve(z)[0]
    c = D.axle_means(loads, act)
    hist_c, hist_f = [], []
    for _ in range(500):
        p_s = np.where(act, c[None, :], np.nan)
        new = p_s + dp.solve(z - st.simulate(p_s)[0])[0]
        delta = np.linalg.norm(new[act] - loads[act]) / np.linalg.norm(new[act])
        loads = new
        if delta < 1e-8:
            break
        f = D.axle_means(loads, act) - c                      # Anderson mixing, as identify_dp
        hist_c, hist_f = (hist_c + [c.copy()])[-act.shape[1] - 1:], (hist_f + [f])[-act.shape[1] - 1:]
        if len(hist_c) >= 2:
            dC, dF = np.diff(np.array(hist_c), axis=0).T, np.diff(np.array(hist_f), axis=0).T
            gamma = np.linalg.lstsq(dF, f, rcond=None)[0]
            c = c + f - (dC + dF) @ gamma
        else:
            c = c + f
    return lam, points, loads


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default=str(ROOT / "problems" / "reference.toml"))
    ap.add_argument("--road", default="ISO-A")
    ap.add_argument("--speed", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=200.0, help="sampling rate [Hz]")
    ap.add_argument("--noise", type=float, default=0.05)
    ap.add_argument("--modes", type=int, default=10)
    ap.add_argument("--lam", type=float, default=0.05, help="lambda for the timed solves")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-dense", action="store_true", help="skip the dense solve")
    ap.add_argument("--no-previous", action="store_true", help="skip the previous path")
    ap.add_argument("--models", default="nodal,modal,truncated",
                    help="comma-separated subset of nodal (FE nodal), modal (FE all modes), truncated (--modes)")
    args = ap.parse_args(argv)

    path = Path(args.problem)
    data = tomllib.loads(path.read_text())
    data.setdefault("road", {})["profile"] = args.road
    data["vehicle"]["speed"] = args.speed
    data.setdefault("measurement", {}).update(sampling_rate=args.rate, noise_level=args.noise)
    problem = problem_from_dict(data, source=path.resolve())
    record = api.simulate(problem)
    z = record.measured_moments
    print(f"record: {path.name}, {args.road}, {args.speed} m/s, {args.rate:g} Hz, noise {args.noise:.0%}: "
          f"{record.n_samples} samples, {record.n_sensors} sensors, {record.axle_forces.shape[1]} axles; "
          f"lambda = {args.lam:g}, median of {args.repeat}")
    print(f"{'model':>14} {'states':>6} {'DP [s]':>9} {'DP+USC [s]':>11} {'USC+GCV [s]':>11} "
          f"{'before [s]':>10} {'ratio':>6} {'max rel diff':>12} "
          f"{'dense build [s]':>15} {'dense solve [s]':>15} {'|DP-dense|/|dense|':>19} "
          f"{'USC load err [%]':>18} {'USC weight err [%]':>19}")
    chosen = set(args.models.split(","))
    if not chosen <= {"nodal", "modal", "truncated"}:
        ap.error(f"--models: nodal, modal or truncated, got {args.models!r}")
    models = [(m, c) for key, m, c in (("nodal", 0, "nodal"), ("modal", 0, "modal"), ("truncated", args.modes, "modal"))
              if key in chosen]
    for modes, coords in models:
        model = model_for_problem(problem, 1.0 / args.rate, modes=modes, coordinates=coords)
        st = record_stages(problem, record, model)
        rho = model.load_penalty(args.lam)

        def run_dp():
            return D.TikhonovDP(st, rho, model.moment_scale).solve(z)[0]

        def run_usc():
            dp = D.TikhonovDP(st, rho, model.moment_scale)
            return D.updated_static_component(dp, z)[0]

        t_dp, loads_dp = median_time(run_dp, args.repeat)
        t_usc, loads_usc = median_time(run_usc, args.repeat)
        # the Gram path (up to D.GRAM_GRID_MAX_BYTES) is fast enough for a median; the DP
        # path (above) is timed once
        gcv_repeat = args.repeat if D._gram_bytes(st) <= D.GRAM_GRID_MAX_BYTES else 1
        t_gcv, est = median_time(lambda: D.identify_dp(problem, record, usc=True, regularization="gcv",
                                                       modes=modes, coordinates=coords), gcv_repeat)
        if args.no_previous:
            t_prev, diff = float("nan"), float("nan")
        else:
            t0 = time.perf_counter()
            lam_prev, pts, loads_prev = previous_path(model, st, z, est.lambda_selection.grid)
            t_prev = time.perf_counter() - t0
            sel = est.lambda_selection
            diffs = [abs(lam_prev / sel.chosen - 1)]
            for new, f in ((sel.gcv, "gcv"), (sel.residual_norms, "residual_norm"),
                           (sel.solution_norms, "solution_norm"), (sel.traces, "trace")):
                old = np.array([getattr(p, f) for p in pts])
                diffs.append(float(np.max(np.abs(np.array(new) / old - 1))))
            diffs.append(float(np.max(np.abs(est.interval_loads[st.active] - loads_prev[st.active]))
                               / np.max(np.abs(loads_prev[st.active]))))
            diff = max(diffs)
        if args.no_dense:
            t_build = t_solve = agree = float("nan")
        else:
            t_build, Phi = median_time(lambda: D.stacked_system(st), max(1, min(args.repeat, 2)))
            t_solve, dense = median_time(lambda: D.solve_dense(Phi, z, rho, model.moment_scale),
                                         max(1, min(args.repeat, 2)))
            agree = np.linalg.norm(loads_dp[st.active] - dense) / np.linalg.norm(dense)
        err = load_error_percent(loads_at_samples(loads_usc, st.active), record.axle_forces)  # at t_j, as identify_dp reports
        w = D.axle_means(loads_usc, st.active)
        werr = 100 * (w / record.static_axle_loads - 1)
        name = {(0, "nodal"): "FE nodal", (0, "modal"): "FE all modes"}.get((modes, coords), f"{modes} modes")
        print(f"{name:>14} {model.n_states:>6} {t_dp:>9.3f} {t_usc:>11.3f} {t_gcv:>11.3f} "
              f"{t_prev:>10.2f} {t_prev / t_gcv:>6.1f} {diff:>12.1e} "
              f"{t_build:>15.2f} {t_solve:>15.2f} {agree:>19.2e} "
              f"{' '.join(f'{e:.2f}' for e in err):>18} {' '.join(f'{e:+.2f}' for e in werr):>19}")
    print(f"load average (1, 5, 15 min) at the end: {' '.join(f'{v:.2f}' for v in os.getloadavg())}; "
          f"'before': the previous path (one DP per lambda, USC steps 3-5 every iteration); "
          f"max rel diff: lambda, GCV values, norms, traces (relative) and loads (relative to the "
          f"largest) against it")


if __name__ == "__main__":
    main()
