"""Cost of the joint geometry-and-weight NLP per vehicle (bwim.estimators.geometry).

The bundled traffic record (problems/traffic.toml: eight vehicles in 60 s, two on the bridge at
once) is simulated, its events found and detected once; then every event is fitted twice: the
first pass builds the solvers of the structures it meets (axle counts x sample bucket), the
second reuses them, as a long record does.  Printed: CPU seconds per vehicle of each pass
(median and max over events, every start and axle-count candidate included), the solvers
built, and the load average.

Run:  PYTHONPATH=$PWD python scripts/benchmark_geometry.py [--problem problems/traffic.toml]
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
import time

import numpy as np

import bwim.cache
from bwim.axle_detection import detect_axles
from bwim.estimators.geometry import SOLVER_CACHE, fit_geometry
from bwim.events import event_records, find_events
from bwim.influence import closed_form
from bwim.problem import load_problem
from bwim.traffic import simulate_traffic

ROOT = Path(__file__).resolve().parent.parent


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--problem", default=str(ROOT / "problems" / "traffic.toml"))
    args = ap.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.1f}")
    p = load_problem(args.problem)
    rec = simulate_traffic(p)
    evs = find_events(rec)
    span = p.bridge.span
    il = closed_form(span, p.sensor_positions)
    events = []
    for _, er in event_records(rec, evs, sensor_positions=p.sensor_positions):
        events.append((er, detect_axles(er, span, axle_detectors=p.axle_detectors, sigma=evs.noise_sigma)))
    bwim.cache.clear()
    for label in ("first pass (builds)", "second pass (cached)"):
        per, total, nveh, starts = [], 0.0, 0, 0
        for er, a in events:
            t0 = time.process_time()
            fit = fit_geometry(er, a, il)
            el = time.process_time() - t0
            total += el
            nveh += len(fit.vehicles)
            starts += fit.starts
            if fit.vehicles:
                per.append(el / len(fit.vehicles))
        print(f"{label}: {len(events)} events, {nveh} vehicles, {starts} Ipopt runs, {total:.2f} s cpu; per "
              f"vehicle median {np.median(per):.3f} s, max {np.max(per):.3f} s; solvers cached "
              f"{SOLVER_CACHE.info().size}; load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
