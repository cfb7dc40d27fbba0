"""Acceptance grid of the joint geometry-and-weight NLP.

For each vehicle of the library (two_axle, three_axle_rigid, three_s_two), speed (10, 20, 30 m/s),
road (smooth, ISO-A, ISO-B), noise (2 %, 5 %) and gauges (the three quarter points; with axle
detectors at 1 m and L - 1 m) a one-vehicle traffic record (200 Hz, 10 elements) is simulated,
then events -> detect_axles -> fit_geometry, the geometry not given.  Printed per case: vehicles
found, axle count (fit/truth), speed error [%], entry error [ms], the largest spacing error [m]
of the spacings >= 2.5 m and < 2.5 m, the gross error minus Method I's given the true geometry
(bwim.identify static on the true problem) [percentage points of the true gross], the gross
error against the truth of the fit (G) and of Method I (G_I) [%], the largest
single-axle error [%], the fit's warnings and its time [s].  Column "nlp": the same fit started
from the true geometry perturbed (speed +3 %, entry +30 ms, spacings +0.3 m) instead of the
detection, to tell detection failures from NLP failures (its count, speed error, largest
spacing error and gross error vs Method I).  Column "truth": the same NLP started at the exact
true geometry, count and static axle weights (one start, no count candidates: the static model's
optimum nearest the truth), its speed, entry and largest spacing errors, and the objective
(``GeometryFit.objective``) from the truth start against the detection start's, E_t / E_d.  Each
case is then "met" (the detection path meets the geometry lines: count exact, speed 0.5 %, entry
5 ms, spacings 0.10 m (those < 2.5 m with detectors only)), or (a) the truth start's optimum is
itself outside a line (no search can meet it with this model) and/or (b) the truth start
reaches a lower objective than the detection start (E_t < E_d: a search or initialisation
failure); "other": neither.  The table at the end counts them per vehicle x road x gauges.

Run:  PYTHONPATH=$PWD python scripts/weigh_accuracy.py [--quick] [--noise 0.02 0.05]
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
import time

import numpy as np

from bwim import identify
from bwim.axle_detection import AxleDetection, DetectedVehicle, detect_axles
from bwim.estimators.geometry import fit_geometry
from bwim.events import event_records, find_events
from bwim.influence import closed_form
from bwim.problem import problem_from_dict
from bwim.traffic import simulate_traffic, traffic_vehicles

ROOT = Path(__file__).resolve().parent.parent
SPAN = 30.0
BRIDGE = {"span": SPAN, "flexural_rigidity": 1.274916e11, "mass_per_length": 12000.0,
          "damping_ratio": 0.02, "elements": 10}


def sensors(detectors):
    pos = [7.5, 15.0, 22.5] + ([1.0, SPAN - 1.0] if detectors else [])
    return {"positions": pos, "axle_detectors": [1.0, SPAN - 1.0] if detectors else []}


def traffic_problem(name, speed, road, detectors, fs, noise):
    return problem_from_dict({
        "bridge": BRIDGE,
        "traffic": {"duration": 2.0 + (SPAN + 20.0) / speed + 1.5, "approach": 0.5,
                    "vehicles": [{"file": f"vehicles/{name}.toml", "speed": speed, "entry_time": 2.0}]},
        "road": {"profile": road, "seed": 4},
        "sensors": sensors(detectors),
        "measurement": {"sampling_rate": fs, "noise_level": noise, "noise_seed": 2}},
        source=ROOT / "problems" / "grid.toml")


def true_problem(name, truth, road, detectors, fs):
    return problem_from_dict({
        "bridge": BRIDGE,
        "vehicles": [{"file": f"vehicles/{name}.toml", "speed": truth.speed, "entry_time": truth.entry_time}],
        "road": {"profile": road, "seed": 4}, "sensors": sensors(detectors),
        "measurement": {"sampling_rate": fs}}, source=ROOT / "problems" / "grid.toml")


def perturbed(truth, det):
    """A detection holding the true geometry perturbed (speed +3 %, entry +30 ms, spacings +0.3 m)."""
    v = truth.speed * 1.03
    d = tuple(s + 0.3 for s in truth.spacings)
    times = tuple(truth.entry_time + 0.03 + float(o) / v for o in np.r_[0.0, np.cumsum(d)])
    x = np.asarray(det.sensor_positions)
    g = 0.9 * truth.gross_weight / truth.axles
    dv = DetectedVehicle(entry_time_s=times[0], speed_m_s=v, axles=truth.axles, spacings_m=d,
                         axle_times_s=times, passage_times_s=tuple(tuple(q + x / v) for q in times),
                         fit_residual=float("nan"), axle_loads_N=(g,) * truth.axles)
    return AxleDetection((dv,), det.sensor_positions, det.detectors, det.noise_sigma)


def exact(truth, det):
    """A detection holding the exact true geometry, count and static axle weights."""
    d = tuple(truth.spacings)
    times = tuple(truth.entry_time + float(o) / truth.speed for o in np.r_[0.0, np.cumsum(d)])
    x = np.asarray(det.sensor_positions)
    dv = DetectedVehicle(entry_time_s=times[0], speed_m_s=truth.speed, axles=truth.axles, spacings_m=d,
                         axle_times_s=times, passage_times_s=tuple(tuple(q + x / truth.speed) for q in times),
                         fit_residual=float("nan"), axle_loads_N=tuple(truth.axle_weights))
    return AxleDetection((dv,), det.sensor_positions, det.detectors, det.noise_sigma)


def meets(fv, truth, detectors, n_found=1):
    """Whether a fitted vehicle meets the issue's geometry lines (count, speed, entry, spacings)."""
    if fv is None or n_found != 1 or fv.axles != truth.axles:
        return False
    e = errors(fv, truth, truth.gross_weight)
    sp = np.array(truth.spacings)
    err = np.abs(np.array(fv.spacings_m) - sp)
    checked = err if detectors else err[sp >= 2.5]
    return bool(abs(e[0]) <= 0.5 and abs(e[1]) <= 5.0 and np.all(checked <= 0.10))


def errors(fv, truth, gross_ref):
    dv = 100 * (fv.speed_m_s / truth.speed - 1)
    dT = 1000 * (fv.entry_time_s - truth.entry_time)
    dG = 100 * (fv.gross_weight_N - gross_ref) / truth.gross_weight
    dGt = 100 * (fv.gross_weight_N / truth.gross_weight - 1)
    long_e = short_e = ax_e = np.nan
    if fv.axles == truth.axles:
        sp = np.array(truth.spacings)
        e = np.abs(np.array(fv.spacings_m) - sp)
        long_e = float(np.max(e[sp >= 2.5])) if np.any(sp >= 2.5) else np.nan
        short_e = float(np.max(e[sp < 2.5])) if np.any(sp < 2.5) else np.nan
        ax_e = float(np.max(np.abs(np.array(fv.axle_weights_N) / np.array(truth.axle_weights) - 1))) * 100
    return dv, dT, long_e, short_e, dG, ax_e, dGt


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--fs", type=float, default=200.0)
    ap.add_argument("--noise", type=float, nargs="+", default=[0.02, 0.05])
    ap.add_argument("--quick", action="store_true", help="20 m/s, smooth and ISO-A, 2 %% noise only")
    ap.add_argument("--whitening", default="ar2", choices=("ar2", "none"))
    args = ap.parse_args()
    speeds = (20.0,) if args.quick else (10.0, 20.0, 30.0)
    roads = ("smooth", "ISO-A") if args.quick else ("smooth", "ISO-A", "ISO-B")
    noises = args.noise[:1] if args.quick else args.noise
    loads = [os.getloadavg()[0]]
    print(f"load average at start: {loads[0]:.1f}")
    print(f"{'vehicle':16s} {'v':>3s} {'road':6s} {'Ep':>4s} {'det':>3s} | {'n':>2s} {'axles':>5s} "
          f"{'dv %':>6s} {'dT ms':>6s} {'dS>=2.5':>7s} {'dS<2.5':>6s} {'dG pp':>6s} {'ax %':>5s} {'s':>5s} "
          f"| nlp: {'axl':>3s} {'dv %':>6s} {'dS':>5s} {'dG pp':>6s} | truth: {'dv %':>6s} {'dT ms':>6s} "
          f"{'dS':>5s} {'Et/Ed':>6s} case | warnings")
    rows, grid = [], []
    for noise in noises:
        for name in ("two_axle", "three_axle_rigid", "three_s_two"):
            for speed in speeds:
                for road in roads:
                    for det in (False, True):
                        p = traffic_problem(name, speed, road, det, args.fs, noise)
                        truth = traffic_vehicles(p)[0]
                        rec = simulate_traffic(p)
                        ref = identify(true_problem(name, truth, road, det, args.fs), rec, method="static")
                        il = closed_form(SPAN, p.sensor_positions)
                        t0 = time.process_time()
                        evs = find_events(rec)
                        found, nlp_from_truth, el = [], None, 0.0
                        det_fit = exact_fit = None
                        for ev, er in event_records(rec, evs, sensor_positions=p.sensor_positions):
                            a = detect_axles(er, SPAN, axle_detectors=p.axle_detectors, sigma=evs.noise_sigma)
                            t1 = time.process_time()
                            fit = fit_geometry(er, a, il, whitening=args.whitening)
                            el += time.process_time() - t1          # the NLP alone (builds included)
                            found += list(fit.vehicles)
                            if nlp_from_truth is None and ev.start <= truth.entry_time <= ev.end:
                                nlp_from_truth = fit_geometry(er, perturbed(truth, a), il, count_candidates=False,
                                                              whitening=args.whitening)
                                det_fit = fit
                                exact_fit = fit_geometry(er, exact(truth, a), il, count_candidates=False, starts=1,
                                                         whitening=args.whitening)
                        ex = exact_fit.vehicles[0] if exact_fit is not None and exact_fit.vehicles else None
                        if ex is not None:
                            ee = errors(ex, truth, ref.gross_weight)
                            e_t, e_d = exact_fit.objective, (det_fit.objective if det_fit.vehicles else np.nan)
                            xtxt = (f"{ee[0]:+6.2f} {ee[1]:+6.1f} {np.nanmax([ee[2], ee[3]]):5.2f} "
                                    f"{e_t / e_d:6.3f}")
                        else:
                            e_t = e_d = np.nan
                            xtxt = "none"
                        in_a = not meets(ex, truth, det)
                        in_b = bool(e_t < e_d * (1 - 1e-6))
                        line = f"{name:16s} {speed:3.0f} {road:6s} {noise:4.2f} {int(det):3d} | {len(found):2d} "
                        nt = (nlp_from_truth.vehicles[0] if nlp_from_truth is not None and nlp_from_truth.vehicles
                              else None)
                        ntxt = "none"
                        if nt is not None:
                            e = errors(nt, truth, ref.gross_weight)
                            ntxt = (f"{nt.axles:3d} {e[0]:+6.2f} {np.nanmax([e[2], e[3]]):5.2f} {e[4]:+6.2f}")
                            nrow = (nt.axles == truth.axles, e)
                        else:
                            nrow = (False, (np.nan,) * 7)
                        if not found:
                            print(line + "  none" + f" | truth: {xtxt}", flush=True)
                            rows.append((det, road, False, (np.nan,) * 7, nrow, el))
                            grid.append((name, road, det, False, in_a, in_b))
                            continue
                        fv = min(found, key=lambda f: abs(f.entry_time_s - truth.entry_time))
                        ok = fv.axles == truth.axles and len(found) == 1
                        e = errors(fv, truth, ref.gross_weight)
                        rows.append((det, road, ok, e, nrow, el))
                        met = meets(fv, truth, det, len(found))
                        grid.append((name, road, det, met, in_a, in_b))
                        codes = ",".join(sorted({w.code for f in found for w in f.warnings}))
                        kind = "met" if met else "".join(c for c, f in (("a", in_a), ("b", in_b)) if f) or "other"
                        print(line + f"{fv.axles:2d}/{truth.axles:<2d} {e[0]:+6.2f} {e[1]:+6.1f} {e[2]:7.3f} "
                              f"{e[3]:6.3f} {e[4]:+6.2f} {e[6]:+6.2f} {100 * (ref.gross_weight / truth.gross_weight - 1):+6.2f} "
                              f"{e[5]:5.1f} {el:5.2f} | {ntxt} | truth: {xtxt} {kind:5s} | {codes}", flush=True)
                        loads.append(os.getloadavg()[0])
    print()
    for det in (False, True):
        r = [q for q in rows if q[0] == det]
        if not r:
            continue
        E = np.array([q[3] for q in r], dtype=float)
        N = np.array([q[4][1] for q in r], dtype=float)

        def mx(a):
            return np.nanmax(np.abs(a)) if np.any(np.isfinite(a)) else np.nan

        sa = [q for q in r if q[1] in ("smooth", "ISO-A")]
        Esa = np.array([q[3] for q in sa], dtype=float)
        print(f"detectors={det}: {len(r)} cases; count exact {sum(q[2] for q in r)}/{len(r)}; "
              f"|speed| max {mx(E[:, 0]):.3f} % (line 0.5); |entry| max {mx(E[:, 1]):.1f} ms (line 5); "
              f"spacing>=2.5 max {mx(E[:, 2]):.3f} m (line 0.10); spacing<2.5 max {mx(E[:, 3]):.3f} m; "
              f"|gross - Method I| max {mx(E[:, 4]):.2f} pp (line 1), median {np.nanmedian(np.abs(E[:, 4])):.2f}; "
              f"|gross - truth| max {mx(E[:, 6]):.2f} %; axle max on smooth/ISO-A "
              f"{mx(Esa[:, 5]):.1f} % (line 10, with detectors); NLP cpu time per vehicle "
              f"median {np.median([q[5] for q in r]):.2f} s, max {np.max([q[5] for q in r]):.2f} s (builds included)")
        print(f"   from the perturbed truth: count exact {sum(q[4][0] for q in r)}/{len(r)}; |speed| max "
              f"{mx(N[:, 0]):.3f} %; |entry| max {mx(N[:, 1]):.1f} ms; spacing>=2.5 max {mx(N[:, 2]):.3f} m; "
              f"<2.5 max {mx(N[:, 3]):.3f} m; |gross - Method I| max {mx(N[:, 4]):.2f} pp")
    print("\ncases per vehicle x road x gauges (a: the truth start's optimum outside a line; b: the truth "
          "start's objective below the detection start's; met: the detection path meets the geometry lines)")
    print(f"{'vehicle':16s} {'road':6s} {'gauges':9s} {'cases':>5s} {'met':>4s} {'(a)':>4s} {'(b)':>4s} "
          f"{'a&b':>4s} {'other':>5s}")
    for name in dict.fromkeys(g[0] for g in grid):
        for road in dict.fromkeys(g[1] for g in grid):
            for det in (False, True):
                c = [g for g in grid if g[:3] == (name, road, det)]
                if not c:
                    continue
                bad = [g for g in c if not g[3]]
                print(f"{name:16s} {road:6s} {'detectors' if det else 'quarter':9s} {len(c):5d} "
                      f"{sum(g[3] for g in c):4d} {sum(g[4] for g in bad):4d} {sum(g[5] for g in bad):4d} "
                      f"{sum(g[4] and g[5] for g in bad):4d} {sum(not g[4] and not g[5] for g in bad):5d}")
    print(f"load average during the run: {min(loads):.1f}-{max(loads):.1f}")


if __name__ == "__main__":
    main()
