"""The FAD detection on a traffic record (bwim.axle_detection over bwim.events): time and errors.

Reads a record written by ``scripts/make_traffic_record.py`` (``measurements.csv``,
``vehicles.csv``, ``problem.toml``), finds its events, detects the vehicles of each and matches
them to the truth (the detected vehicle whose entry time is nearest, within 0.5 s).  Prints the
events' and the detection's wall and CPU time (total, per event, per vehicle), the vehicles found
and missed, the axle counts right, and the speed and entry time errors (median, 95 %, max), with
the load average.

Run:  PYTHONPATH=$PWD python scripts/axle_detection_record.py out/traffic_hour
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
import time

import numpy as np

from bwim.axle_detection import detect_record
from bwim.events import find_events
from bwim.traffic import read_vehicles


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("record", help="folder of make_traffic_record.py")
    ap.add_argument("--detectors", default="1,29", help="axle detector positions [m], '' for none")
    ap.add_argument("--verbose", action="store_true", help="print each vehicle off by 2 %% or 20 ms")
    args = ap.parse_args()
    folder = Path(args.record)
    import tomllib

    spec = tomllib.loads((folder / "problem.toml").read_text())      # bridge and sensors only
    span, positions = float(spec["bridge"]["span"]), spec["sensors"]["positions"]
    truth = read_vehicles(folder / "vehicles.csv")
    detectors = [float(d) for d in args.detectors.split(",") if d]
    meas = folder / "measurements.csv"
    print(f"load average at start: {os.getloadavg()[0]:.1f}")
    t0, c0 = time.perf_counter(), time.process_time()
    found = find_events(meas)
    t1, c1 = time.perf_counter(), time.process_time()
    per_event, vehicles = [], []
    for ev, det in detect_record(meas, found, span, positions, detectors):
        per_event.append((time.perf_counter(), time.process_time()))
        vehicles += list(det.vehicles)
    t2, c2 = time.perf_counter(), time.process_time()
    n_ev = max(1, len(found))
    print(f"{len(truth)} vehicles in the truth, {len(found)} events; events found in {t1 - t0:.1f} s "
          f"(CPU {c1 - c0:.1f} s); detection {t2 - t1:.1f} s (CPU {c2 - c1:.1f} s): "
          f"{(t2 - t1) / n_ev:.3f} s per event, {(t2 - t1) / max(1, len(truth)):.3f} s per vehicle "
          f"(CPU {(c2 - c1) / n_ev:.3f} / {(c2 - c1) / max(1, len(truth)):.3f})")
    entries = np.array([v.entry_time_s for v in vehicles])
    dv, dT, right, missed = [], [], 0, 0
    for tv in truth:
        if entries.size == 0:
            missed += 1
            continue
        i = int(np.argmin(np.abs(entries - tv.entry_time)))
        if abs(entries[i] - tv.entry_time) > 0.5:
            missed += 1
            if args.verbose:
                print(f"  vehicle {tv.vehicle} (event {tv.event}) at {tv.entry_time:.2f} s missed")
            continue
        v = vehicles[i]
        dv.append(100 * (v.speed_m_s / tv.speed - 1))
        dT.append(1000 * (v.entry_time_s - tv.entry_time))
        right += v.axles == tv.axles
        if args.verbose and (abs(dv[-1]) > 2 or abs(dT[-1]) > 20 or v.axles != tv.axles):
            print(f"  vehicle {tv.vehicle} (event {tv.event}) at {tv.entry_time:.2f} s: speed {tv.speed:.2f}"
                  f" -> {v.speed_m_s:.2f}, entry {dT[-1]:+.1f} ms, axles {tv.axles} -> {v.axles}")
    dv, dT = np.abs(dv), np.abs(dT)
    print(f"detected {len(vehicles)} vehicles; truth matched {len(truth) - missed}, missed {missed}; "
          f"axle count right {right}/{len(truth)}")
    if dv.size:
        print(f"|speed error| median {np.median(dv):.2f} % 95% {np.percentile(dv, 95):.2f} % max "
              f"{dv.max():.2f} %; |entry error| median {np.median(dT):.1f} ms 95% "
              f"{np.percentile(dT, 95):.1f} ms max {dT.max():.1f} ms")
    print(f"load average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
