"""Influence-line calibration: the example's records and a small study.

    python scripts/calibration_study.py example   # writes problems/calibration/run_*.csv
    python scripts/calibration_study.py study     # prints the study's figures

``example`` simulates the two calibration runs of problems/calibration/runs.toml (the 2-axle
truck at 10 and 20 m/s on the partly fixed bridge of problems/calibration/partly_fixed.toml,
200 Hz, 3 % noise) with ``bwim.simulate`` and writes their ``t, M_1..M_3`` files.

``study`` calibrates from the reference truck at 10 and 20 m/s on the simply supported
reference bridge and on bridges with rotational springs of 0.5, 1 and 2 EI/L at each support,
noise-free and with 5 % noise, by the plain matrix method (lambda = 0, no vibration model), with
GCV alone, and with GCV and the vibration model (the default); then weighs the trucks of
problems/vehicles/ at 12, 15 and 25 m/s by Method I with the calibrated line, the FE line and
the closed form (Eq. 3.56).  Line errors are max |IL - IL_FE| over the span in % of the FE
line's peak; weight errors are Eq. 3.88 in %.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
import sys

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import bwim  # noqa: E402
from bwim.calibration import CalibrationRun, calibrate, line_error_percent  # noqa: E402
from bwim.influence import resolve  # noqa: E402
from bwim.scoring import weight_error_percent  # noqa: E402
from bwim.problem import problem_from_dict  # noqa: E402

PROBLEMS = ROOT / "problems"
EXAMPLE = PROBLEMS / "calibration"
TRUCKS = ("two_axle.toml", "three_axle_rigid.toml", "three_s_two.toml")


def simulate(problem):
    return bwim.simulate(problem)


def truck_problem(base, truck: str, speed: float, noise: float, seed: int, rate: float = 250.0):
    """``base``'s bridge and sensors with one truck of the library at ``speed`` [m/s]."""
    b = base.bridge
    return problem_from_dict({
        "bridge": {"span": b.span, "flexural_rigidity": b.flexural_rigidity,
                   "mass_per_length": b.mass_per_length, "damping_ratio": b.damping_ratio,
                   "elements": b.elements,
                   "support_rotational_stiffness": list(b.support_rotational_stiffness),
                   "support_vertical_stiffness": list(b.support_vertical_stiffness)},
        "vehicles": [{"file": f"vehicles/{truck}", "speed": speed}],
        "sensors": {"positions": list(base.sensor_positions)},
        "measurement": {"sampling_rate": rate, "noise_level": noise, "noise_seed": seed},
    }, source=PROBLEMS / "calibration_study.toml")


def write_example():
    problem = bwim.load_problem(EXAMPLE / "partly_fixed.toml")
    for speed, seed in ((10.0, 11), (20.0, 21)):
        q = truck_problem(problem, "two_axle.toml", speed, noise=0.03, seed=seed, rate=200.0)
        rec = simulate(q)
        path = EXAMPLE / f"run_2axle_{int(speed)}ms.csv"
        cols = np.column_stack([rec.t, rec.measured_moments])
        names = ["t"] + [f"M_{j + 1}" for j in range(rec.n_sensors)]
        np.savetxt(path, cols, delimiter=",", header=",".join(names), comments="", fmt="%.9g")
        print(f"wrote {path} ({rec.n_samples} samples)")


def study():
    ref = bwim.load_problem(PROBLEMS / "reference.toml")
    ei, span = ref.bridge.flexural_rigidity, ref.bridge.span
    variants = (("default (GCV + vibration)", {}),
                ("GCV, no vibration model", {"vibration": "none"}),
                ("plain matrix method", {"vibration": "none", "regularization": 0.0}))
    for fixity in (0.0, 0.5, 1.0, 2.0):
        bridge = dataclasses.replace(ref.bridge, support_rotational_stiffness=fixity * ei / span)
        base = dataclasses.replace(ref, bridge=bridge)
        fe = resolve(base, "fe")
        for noise in (0.0, 0.05):
            runs = []
            for speed in (10.0, 20.0):
                q = truck_problem(base, "two_axle.toml", speed, noise, seed=int(speed))
                runs.append(CalibrationRun.from_problem(q, simulate(q), name=f"{speed:g} m/s"))
            print(f"\nsupport springs {fixity:g} EI/L, noise {100 * noise:g} %")
            cals = {}
            for label, kw in variants:
                cal = calibrate(base, runs, reestimate=False, **kw)
                cals[label] = cal
                f = ", ".join(f"{v:.2f}" for v in cal.vibration_frequencies) or "-"
                print(f"  {label:28s} line error [%] {np.round(line_error_percent(cal, fe), 2)}"
                      f"  lambda {np.array2string(cal.regularization, precision=3)}  f [Hz] {f}")
            cal = cals[variants[0][0]]
            for truck in TRUCKS:
                for speed in (12.0, 15.0, 25.0):
                    q = truck_problem(base, truck, speed, noise, seed=100 + int(speed))
                    rec = simulate(q)
                    errs = []
                    for il in (cal.influence_lines, "fe", "closed-form"):
                        est = bwim.identify(q, rec, method="static", influence_lines=il)
                        errs.append(weight_error_percent(est.axle_weights, q.static_axle_loads)[-1])
                    print(f"    {truck:22s} {speed:4.0f} m/s  gross error [%]: calibrated "
                          f"{errs[0]:+6.2f}  FE {errs[1]:+6.2f}  closed form {errs[2]:+7.2f}")


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "study"
    if what == "example":
        write_example()
    elif what == "study":
        study()
    else:
        sys.exit(f"usage: {sys.argv[0]} [example|study]")
