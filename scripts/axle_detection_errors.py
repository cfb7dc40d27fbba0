"""The FAD detection's errors over a grid (bwim.axle_detection).

For each vehicle of the library (two_axle, three_axle_rigid, three_s_two), speed (10, 20, 30
m/s), road (smooth, ISO-A), noise (2 %, 5 %) and gauges (the quarter points alone; with axle
detectors at 1 m and L - 1 m) a one-vehicle traffic record (200 Hz, 10 elements) is simulated,
its events found and the vehicles detected; printed: vehicles found, axle count right?, speed
error [%], entry time error [ms], the largest spacing error [m] of the spacings >= 2.5 m and of
the shorter ones (when the count is right), the fit residual [noise units] and the detection's
wall and CPU time per event [s] (events found and axles detected, the simulation excluded); the summary rows
give the medians and maxima, and the load average at start and end.

Run:  PYTHONPATH=$PWD python scripts/axle_detection_errors.py [--fs 200] [--noise 0.02 0.05]
      [--roads smooth ISO-A] [--vehicles two_axle ...] [--speeds 10 20 30]
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
import time

import numpy as np

from bwim.axle_detection import detect_record
from bwim.events import find_events
from bwim.problem import problem_from_dict
from bwim.traffic import simulate_traffic, traffic_vehicles

ROOT = Path(__file__).resolve().parent.parent
SPAN = 30.0


def problem(name, speed, road, detectors, fs, noise):
    return problem_from_dict({
        "bridge": {"span": SPAN, "flexural_rigidity": 1.274916e11, "mass_per_length": 12000.0,
                   "damping_ratio": 0.02, "elements": 10},
        "traffic": {"duration": 2.0 + (SPAN + 20.0) / speed + 1.5, "approach": 0.5,
                    "vehicles": [{"file": f"vehicles/{name}.toml", "speed": speed, "entry_time": 2.0}]},
        "road": {"profile": road, "seed": 4},
        "sensors": {"positions": [7.5, 15.0, 22.5] + ([1.0, SPAN - 1.0] if detectors else []),
                    "axle_detectors": [1.0, SPAN - 1.0] if detectors else []},
        "measurement": {"sampling_rate": fs, "noise_level": noise, "noise_seed": 2}},
        source=ROOT / "problems" / "grid.toml")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--fs", type=float, default=200.0)
    ap.add_argument("--noise", type=float, nargs="+", default=[0.02, 0.05])
    ap.add_argument("--roads", nargs="+", default=["smooth", "ISO-A"])
    ap.add_argument("--vehicles", nargs="+", default=["two_axle", "three_axle_rigid", "three_s_two"])
    ap.add_argument("--speeds", type=float, nargs="+", default=[10.0, 20.0, 30.0])
    ap.add_argument("--detectors", type=int, nargs="+", default=[0, 1])
    args = ap.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.1f}")
    print(f"{'vehicle':16s} {'v':>4s} {'road':6s} {'Ep':>4s} {'det':>3s} | {'n':>2s} {'axles':>5s} "
          f"{'dv %':>6s} {'dT ms':>6s} {'dS>=2.5':>7s} {'dS<2.5':>7s} {'res':>5s} {'s/ev':>5s} {'cpu':>5s}")
    rows = []
    for noise in args.noise:
        for name in args.vehicles:
            for speed in args.speeds:
                for road in args.roads:
                    for det in (bool(d) for d in args.detectors):
                        p = problem(name, speed, road, det, args.fs, noise)
                        truth = traffic_vehicles(p)[0]
                        rec = simulate_traffic(p)
                        t0, c0 = time.perf_counter(), time.process_time()
                        events = find_events(rec)
                        found = [v for _, a in detect_record(rec, events, SPAN,
                                                             p.sensor_positions, p.axle_detectors)
                                 for v in a.vehicles]
                        el = (time.perf_counter() - t0) / max(1, len(events))
                        cpu = (time.process_time() - c0) / max(1, len(events))
                        line = f"{name:16s} {speed:4.0f} {road:6s} {noise:4.2f} {int(det):3d} | {len(found):2d} "
                        if not found:
                            print(line + "  none", flush=True)
                            rows.append((det, False, np.nan, np.nan, np.nan, np.nan, el, cpu))
                            continue
                        v = found[0]
                        ok = v.axles == truth.axles
                        dv = 100 * (v.speed_m_s / speed - 1)
                        dT = 1000 * (v.entry_time_s - truth.entry_time)
                        long_e = short_e = np.nan
                        if ok:
                            sp, e = np.array(truth.spacings), np.abs(np.array(v.spacings_m) - truth.spacings)
                            long_e = float(np.max(e[sp >= 2.5])) if np.any(sp >= 2.5) else np.nan
                            short_e = float(np.max(e[sp < 2.5])) if np.any(sp < 2.5) else np.nan
                        rows.append((det, ok and len(found) == 1, dv, dT, long_e, short_e, el, cpu))
                        print(line + f"{v.axles:2d}/{truth.axles:<2d} {dv:+6.2f} {dT:+6.1f} {long_e:7.2f} "
                              f"{short_e:7.2f} {v.fit_residual:5.1f} {el:5.2f} {cpu:5.2f}", flush=True)
    for det in sorted({q[0] for q in rows}):
        r = [q for q in rows if q[0] == det]
        dv = np.abs([q[2] for q in r])
        dT = np.abs([q[3] for q in r])
        print(f"detectors={det}: count right {sum(q[1] for q in r)}/{len(r)}; |dv| median "
              f"{np.nanmedian(dv):.2f} % max {np.nanmax(dv):.2f} %; |dT| median {np.nanmedian(dT):.1f} ms "
              f"max {np.nanmax(dT):.1f} ms; spacing>=2.5 max {np.nanmax([q[4] for q in r] + [np.nan]):.2f} m; "
              f"<2.5 max {np.nanmax([q[5] for q in r] + [np.nan]):.2f} m; time per event median "
              f"{np.median([q[6] for q in r]):.3f} s max {np.max([q[6] for q in r]):.3f} s (CPU median "
              f"{np.median([q[7] for q in r]):.3f} s max {np.max([q[7] for q in r]):.3f} s)")
    print(f"load average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
