"""Real-time factor of the moving-horizon estimator with its defaults, against the previous path
in the same run.

The record: ``problems/reference.toml`` (smooth road, 20 m/s, no noise) sampled at each of
``--rates``; the model and window are the defaults (all FE DOFs as modes, 120 states; W = 0.5 s
capped at 100 samples, a solve every W / 5 samples), lambda DP+USC's GCV choice on the record (or
``--lam``).  For each rate it runs

* **default**: ``MovingHorizonEstimator`` with the default solver (``direct``: the condensed
  window's QP data in NumPy and its linear solve) and the arrival cost advanced a step at a time
  (``ArrivalCost.advance``);
* **before**: the previous path: OSQP on the CasADi-condensed window and the arrival cost
  updated sample by sample (``ArrivalCost.step``),

and prints, as medians over ``--repeat`` runs after a warm-up (the window problem is built once
per structure and cached), the real-time factor (wall time of all windows / record duration),
the time per window and per window solve (QP data + solve), the ratio before / default, the
largest difference of the emitted loads (relative to the largest load), and the last window's
loads against the whole-record DP+USC solution (equal with the exact arrival cost: the measure
of each path's own accuracy), with the machine's load average.

Run:  python scripts/benchmark_mhe.py [--rates 200,1000] [--repeat 3] [--lam 2.15]
"""
from __future__ import annotations

import argparse
from contextlib import contextmanager
import os
import statistics
import tomllib
from pathlib import Path

import numpy as np

import bwim.api as api
from bwim.estimators import dp as D
from bwim.estimators import mhe as M
from bwim.estimators.mhe.arrival import ArrivalCost
from bwim.estimators.mhe.estimator import window_and_step
from bwim.model.statespace import model_for_problem, record_stages
from bwim.problem import problem_from_dict

ROOT = Path(__file__).resolve().parent.parent


@contextmanager
def sample_by_sample_arrival():
    """ArrivalCost.advance as the loop of ArrivalCost.step it replaced (the previous path)."""
    fast = ArrivalCost.advance

    def advance(self, z, G, D_, active):
        for j in range(len(z)):
            self.step(z[j], G[j], D_[j], active[j])

    ArrivalCost.advance = advance
    try:
        yield
    finally:
        ArrivalCost.advance = fast


def timed_runs(est, z, duration, repeat):
    est.run(z)                                               # warm-up (builds the window once)
    rtf, win, sol, res = [], [], [], None
    for _ in range(repeat):
        res = est.run(z)
        rtf.append(float(np.sum(res.window_times)) / duration)
        win.append(float(np.median(res.window_times)))
        sol.append(float(np.median(res.solve_times)))
    return statistics.median(rtf), statistics.median(win), statistics.median(sol), res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default=str(ROOT / "problems" / "reference.toml"))
    ap.add_argument("--rates", default="200,1000", help="sampling rates [Hz], comma-separated")
    ap.add_argument("--lam", type=float, default=None, help="lambda (default: DP+USC's GCV choice)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    path = Path(args.problem)
    print(f"{'rate [Hz]':>9} {'samples':>7} {'W':>4} {'step':>4} {'windows':>7} {'lambda':>8} {'path':>8} "
          f"{'solver':>7} {'RTF':>6} {'window [ms]':>11} {'solve [ms]':>10} {'ratio':>6} "
          f"{'vs before':>9} {'last window vs DP+USC':>21}")
    for rate in (float(r) for r in args.rates.split(",")):
        data = tomllib.loads(path.read_text())
        data.setdefault("measurement", {})["sampling_rate"] = rate
        problem = problem_from_dict(data, source=path.resolve())
        record = api.simulate(problem)
        h = 1.0 / rate
        z = record.measured_moments
        lam = args.lam or api.identify(problem, record, method="dp-usc", regularization="gcv").info["lambda"]
        model = model_for_problem(problem, h)
        st = record_stages(problem, record, model)
        N = st.n_stages
        duration = N * h
        W, step = window_and_step(None, None, h, N)
        rho = model.load_penalty(lam)
        dp = D.TikhonovDP(st, rho, model.moment_scale)
        whole = D.updated_static_component(dp, z, tolerance=1e-13)[0]
        with sample_by_sample_arrival():
            before = timed_runs(M.MovingHorizonEstimator(st, rho, model.moment_scale, W, step=step, solver="osqp"),
                                z, duration, args.repeat)
        default = timed_runs(M.MovingHorizonEstimator(st, rho, model.moment_scale, W, step=step),
                             z, duration, args.repeat)
        scale = np.nanmax(np.abs(before[3].loads))
        for name, solver, (rtf, win, sol, res) in (("before", "osqp", before), ("default", M.DEFAULT_SOLVER, default)):
            diff = np.nanmax(np.abs(res.loads - before[3].loads)) / scale
            exact = np.nanmax(np.abs(res.last_window_loads - whole[N - W:])) / np.nanmax(np.abs(whole))
            print(f"{rate:>9g} {N:>7} {W:>4} {step:>4} {res.window_starts.size:>7} {lam:>8.3g} {name:>8} "
                  f"{solver:>7} {rtf:>6.3f} {1e3 * win:>11.1f} {1e3 * sol:>10.1f} {before[0] / rtf:>6.1f} "
                  f"{diff:>9.1e} {exact:>21.1e}")
    print(f"load average (1, 5, 15 min) at the end: {' '.join(f'{v:.2f}' for v in os.getloadavg())}; "
          f"median of {args.repeat} runs; RTF = wall time of all windows / record duration; 'vs before': "
          f"largest difference of the emitted loads / largest load")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
