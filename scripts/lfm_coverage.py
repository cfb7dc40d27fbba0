"""Coverage of the latent force model's 95 % weight intervals on the reference crossing.

The reference set-up (problems/reference.toml) at 200 Hz and 5 % noise, ISO-A at 20 m/s: one
crossing and ``--seeds`` noise seeds (``add_noise`` on the noise-free moments), the hyperparameters
fitted once on the first seed and held (default) or fitted on every seed (``--fit``); or, with
``--vary-road``, a new road profile for every seed as well (a new crossing each time: the dynamic
loads vary as the prior says they may).  Prints how often the gross weight's and each axle
weight's 95 % interval covers the truth, the posterior standard deviations and the errors' mean
and spread over the seeds, the median time and the load average.

Over noise seeds on one crossing the errors spread only by the noise, while the posterior
standard deviation also holds the uncertainty about this crossing's dynamic loads (which the
noise seeds do not resample), so that coverage is the noise-only one and comes out above 95 %.

Run:  python scripts/lfm_coverage.py [--seeds 200] [--fit] [--vary-road] [--road ISO-C --speed 10]
      [--components bandpass resonant]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bwim  # noqa: E402
from bwim.model.measurement import add_noise  # noqa: E402
from lfm_reference import record  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=200)
    ap.add_argument("--fit", action="store_true", help="fit the hyperparameters on every seed")
    ap.add_argument("--vary-road", action="store_true", help="a new road profile for every seed")
    ap.add_argument("--road", default="ISO-A")
    ap.add_argument("--speed", type=float, default=20.0)
    ap.add_argument("--components", nargs="+", default=None,
                    help="the LFM's components (lfm_components), e.g. bandpass resonant; default the settings'")
    args = ap.parse_args(argv)
    opts = {} if args.components is None else {"components": tuple(args.components)}
    problem, rec = record(args.road, args.speed, 1)
    hyp = None if args.fit else bwim.identify(problem, rec, method="lfm", **opts).details["lfm_hyperparameters"]
    truth = rec.static_axle_loads
    errs, sds, gsds, times, warns = [], [], [], [], 0
    for s in range(1, args.seeds + 1):
        if args.vary_road:
            problem, r = record(args.road, args.speed, s)
        else:
            r = dataclasses.replace(rec, measured_moments=add_noise(rec.moments, 0.05, 1000 + s))
        t0 = time.perf_counter()
        e = bwim.identify(problem, r, method="lfm", **opts, **({} if hyp is None else {"hyperparameters": hyp}))
        times.append(time.perf_counter() - t0)
        warns += bool(e.warnings)
        errs.append(e.axle_weights - truth)
        sds.append(e.details["axle_weights_std_N"])
        gsds.append(e.details["gross_weight_std_N"])
    errs, sds, gsds = np.array(errs), np.array(sds), np.array(gsds)
    axle = (np.abs(errs) <= 1.96 * sds).mean(axis=0)
    gross = (np.abs(errs.sum(axis=1)) <= 1.96 * gsds).mean()
    mode = "vary road" if args.vary_road else ("fit every seed" if args.fit else "hyperparameters held")
    mode += f", components {' '.join(args.components) if args.components else 'default'}"
    print(f"{args.road} {args.speed:g} m/s, {args.seeds} seeds ({mode}): gross covered {gross:.1%}, "
          f"axles {', '.join(f'{c:.1%}' for c in axle)}")
    print(f"  gross error mean {errs.sum(axis=1).mean():.0f} N, spread {errs.sum(axis=1).std():.0f} N; "
          f"posterior std median {np.median(gsds):.0f} N")
    print(f"  axle errors mean {np.round(errs.mean(axis=0))} N, spread {np.round(errs.std(axis=0))} N; "
          f"posterior std median {np.round(np.median(sds, axis=0))} N")
    print(f"  records with warnings {warns}; median time {np.median(times):.2f} s "
          f"(load average {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
