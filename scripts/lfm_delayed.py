"""The delayed-road prior (``lfm_sharing = "delayed"``) on the reference crossings, beside the default.

Per seed (the reference set-up, 200 Hz, 5 % noise): load error (Eq. 3.86) / the constant
baseline's, the worst static axle weight error (Eq. 3.88), the time of each identification (the
first variant's in the same run), the log-likelihood of each fitted model (physical units:
comparable between the priors of one record) and the load average.  Variants: "default" (the
default settings), "S3" (shared, three resonant components), "C3" (coupled, the same), "D3"
(delayed, the same: two body modes on the delayed road, each axle on its own road with its
residual, the axle hop each axle's own), "DB3" (D3 with band-pass body modes), "D2" (delayed with
the default components).

Run:  python scripts/lfm_delayed.py [--cases ISO-C:10 ISO-A:20] [--seeds 1 2 3] [--variants default D3]
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

import bwim
from bwim.scoring import load_error_percent, weight_error_percent

from lfm_reference import record

THREE = dict(components=["resonant"] * 3, frequency_bounds=[(0.5, 3.0), (1.5, 6.0), (6.0, 40.0)],
             damping_bounds=(0.02, 1.0))
VARIANTS = {"default": {}, "S3": dict(THREE), "C3": dict(THREE, sharing="coupled"),
            "D3": dict(THREE, sharing="delayed"), "D2": dict(sharing="delayed"),
            "DB3": dict(THREE, sharing="delayed", components=["bandpass", "bandpass", "resonant"])}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=["ISO-C:10"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--variants", nargs="+", default=["default", "D3"])
    args = ap.parse_args(argv)
    for case in args.cases:
        road, speed = case.split(":")
        rows = {v: [] for v in args.variants}
        for seed in args.seeds:
            problem, rec = record(road, float(speed), seed)
            truth = rec.axle_forces
            base = load_error_percent(np.where(np.isfinite(truth), rec.static_axle_loads, np.nan), truth)
            for v in args.variants:
                t0 = time.perf_counter()
                est = bwim.identify(problem, rec, method="lfm", **VARIANTS[v])
                dt = time.perf_counter() - t0
                d = est.details
                r = dict(ratio=float(np.mean(load_error_percent(est.loads, truth) / base)),
                         w=float(np.abs(weight_error_percent(est.axle_weights, rec.static_axle_loads)).max()),
                         t=dt, ll=d["lfm_log_likelihood"], it=d["lfm_fit_iterations"],
                         fb=int(d["lfm_fit_fallback"]), load=os.getloadavg()[0])
                rows[v].append(r)
                print(f"{road} {speed} m/s seed {seed} {v}: " + ", ".join(f"{k} {x:.4g}" for k, x in r.items())
                      + f" ll {d['lfm_log_likelihood']:.1f}" + (f"  delays {d.get('lfm_axle_delays_s')}" if "lfm_axle_delays_s" in d else ""), flush=True)
        ref = args.variants[0]
        for v in args.variants:
            rr = rows[v]
            dll = np.mean([a["ll"] - b["ll"] for a, b in zip(rr, rows[ref])])
            print(f"{road} {speed} m/s {v} over seeds {args.seeds}: ratio {np.mean([r['ratio'] for r in rr]):.3f} "
                  f"({' '.join('%.3f' % r['ratio'] for r in rr)}), worst weight error {np.mean([r['w'] for r in rr]):.2f} %, "
                  f"median time {np.median([r['t'] for r in rr]):.2f} s ({np.median([r['t'] / b['t'] for r, b in zip(rr, rows[ref])]):.2f}x {ref}), "
                  f"log-lik - {ref} {dll:+.1f}, fallbacks {sum(r['fb'] for r in rr)} (load average {os.getloadavg()[0]:.1f})",
                  flush=True)


if __name__ == "__main__":
    main()
