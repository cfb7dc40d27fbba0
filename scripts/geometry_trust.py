"""The joint NLP's trust measures on the bundled problems (clean) and on faults.

Each bundled problem with a vehicle (problems/*.toml) is simulated, its vehicles detected in the
whole record (bwim.axle_detection) and fitted (bwim.estimators.geometry.fit_geometry, closed-form
lines); printed per vehicle: axles, fit residual [noise sigmas], relative residual, condition
(largest |weight correlation|) and the warnings.  Faults: the reference record with one gauge's
sign flipped and with the moments of a five-axle vehicle (static_5axle) fitted from a two-axle
detection with the count held.  The thresholds of bwim.estimators.geometry (MAX_FIT_RESIDUAL,
MAX_RELATIVE_RESIDUAL, MAX_WEIGHT_CORRELATION) rest on these figures.

Run:  PYTHONPATH=$PWD python scripts/geometry_trust.py
"""
from __future__ import annotations

from dataclasses import replace
import os
from pathlib import Path

from bwim import api
from bwim.axle_detection import detect_axles
from bwim.estimators.geometry import fit_geometry
from bwim.influence import closed_form
from bwim.problem import load_problem

ROOT = Path(__file__).resolve().parent.parent
PROBLEMS = ("static_5axle", "reference", "noise_1pct", "noise_5pct", "rough_road_iso_a", "rough_road_iso_c",
            "speed_10ms", "speed_20ms", "speed_30ms", "static_3axle", "event_two_trucks")


def show(label, fit):
    if not fit.vehicles:
        print(f"{label:22s} no vehicle {[w.code for w in fit.warnings]}")
    for i, v in enumerate(fit.vehicles, 1):
        print(f"{label:22s} {i} {v.axles} axles  residual {v.fit_residual:9.2f} sigma  relative "
              f"{v.relative_residual:6.3f}  condition {v.condition:6.3f}  {fit.solver.status:27s} "
              f"{','.join(w.code for w in v.warnings) or '-'}", flush=True)


def main():
    print(f"load average at start: {os.getloadavg()[0]:.1f}")
    for name in PROBLEMS:
        p = load_problem(ROOT / "problems" / f"{name}.toml")
        if p.crosses == "geometry":       # geometry only: its bundled measured record
            from bwim.io import read_measurements

            rec = read_measurements(ROOT / "problems" / "data" / "five_axle_record.csv", p)
            rec = replace(rec, sensor_positions=p.sensor_positions)
        else:
            rec = api.simulate(p)
        il = closed_form(p.bridge.span, p.sensor_positions)
        a = detect_axles(rec, p.bridge.span, axle_detectors=p.axle_detectors)
        show(name, fit_geometry(rec, a, il))
        if name == "reference":
            z = rec.measured_moments.copy()
            z[:, 1] *= -1
            show("fault: sign flipped", fit_geometry(replace(rec, measured_moments=z), a, il))
        if name == "static_5axle" and a.vehicles:
            v = a.vehicles[0]
            two = replace(v, axles=2, spacings_m=(sum(v.spacings_m),), axle_times_s=(v.axle_times_s[0], v.axle_times_s[-1]),
                          passage_times_s=(v.passage_times_s[0], v.passage_times_s[-1]),
                          axle_loads_N=(v.axle_loads_N[0], sum(v.axle_loads_N[1:])))
            show("fault: 5 axles as 2", fit_geometry(rec, replace(a, vehicles=(two,)), il, count_candidates=False))
    print(f"load average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
