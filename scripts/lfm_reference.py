"""The reference-crossing acceptance lines of the latent force model: LFM against DP+USC and the constant baseline.

The reference set-up (problems/reference.toml) at 200 Hz and 5 % noise on an ISO-A road at
20 m/s and an ISO-C road at 10 m/s: load error (Eq. 3.86) as a ratio of the constant baseline's
(each axle's true static load held), the static axle weights' errors (Eq. 3.88), the gross
weight's 95 % interval, and the identification time (median over the seeds, with the DP+USC time
of the same run and the load average).

Run:  python scripts/lfm_reference.py [--seeds 1 2 3] [--components bandpass resonant]
"""
from __future__ import annotations

import argparse
import os
import time
import tomllib
from pathlib import Path

import numpy as np

import bwim
from bwim.problem import problem_from_dict
from bwim.scoring import load_error_percent, weight_error_percent

ROOT = Path(__file__).resolve().parent.parent
CASES = (("ISO-A", 20.0), ("ISO-C", 10.0))


def record(road, speed, seed):
    data = tomllib.loads((ROOT / "problems" / "reference.toml").read_text())
    data["road"].update(profile=road, seed=seed)
    data["vehicle"]["speed"] = speed
    data["measurement"].update(sampling_rate=200.0, noise_level=0.05, noise_seed=seed)
    problem = problem_from_dict(data, source=ROOT / "problems" / "reference.toml")
    return problem, bwim.simulate(problem)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--components", nargs="+", default=None,
                    help="the LFM's components (lfm_components), e.g. bandpass resonant; default the settings'")
    args = ap.parse_args(argv)
    lfm_options = {} if args.components is None else {"components": tuple(args.components)}
    for road, speed in CASES:
        rows = []
        for seed in args.seeds:
            problem, rec = record(road, speed, seed)
            truth = rec.axle_forces
            base = load_error_percent(np.where(np.isfinite(truth), rec.static_axle_loads, np.nan), truth)
            t0 = time.perf_counter()
            usc = bwim.identify(problem, rec, method="dp-usc", modes=10)
            t_usc = time.perf_counter() - t0
            t0 = time.perf_counter()
            lfm = bwim.identify(problem, rec, method="lfm", **lfm_options)
            t_lfm = time.perf_counter() - t0
            true_w = rec.static_axle_loads
            gs = lfm.details["gross_weight_std_N"]
            rows.append(dict(usc=np.mean(load_error_percent(usc.loads, truth) / base),
                             lfm=np.mean(load_error_percent(lfm.loads, truth) / base),
                             w_usc=np.abs(weight_error_percent(usc.axle_weights, true_w)).max(),
                             w_lfm=np.abs(weight_error_percent(lfm.axle_weights, true_w)).max(),
                             covered=abs(lfm.gross_weight - true_w.sum()) <= 1.96 * gs,
                             t_usc=t_usc, t_lfm=t_lfm, load=os.getloadavg()[0], flags=len(lfm.warnings)))
            print(f"{road} {speed:g} m/s seed {seed}: " + ", ".join(f"{k} {v:.3g}" for k, v in rows[-1].items()),
                  flush=True)
        mean = {k: np.mean([r[k] for r in rows]) for k in ("usc", "lfm", "w_usc", "w_lfm", "covered")}
        med = {k: np.median([r[k] for r in rows]) for k in ("t_usc", "t_lfm")}
        print(f"{road} {speed:g} m/s mean over {len(rows)} seeds: load error / baseline DP+USC {mean['usc']:.3f}, "
              f"LFM {mean['lfm']:.3f}; worst axle weight error [%] DP+USC {mean['w_usc']:.2f}, LFM {mean['w_lfm']:.2f}; "
              f"gross 95 % interval covers {mean['covered']:.0%}; median time DP+USC {med['t_usc']:.2f} s, "
              f"LFM {med['t_lfm']:.2f} s (load average {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
