"""Regenerate the example data files of problems/data/ (deterministic: fixed seeds).

* ``measured_record.csv``: a stand-in for a measured strain-gauge record, t, M_1..M_3 [s, N m], at
  250 Hz: the reference two-axle truck (problems/reference.toml) at 18 m/s on an ISO-A road,
  simulated by the coupled model, 2 % gauge noise, with 0.3 s of the empty bridge recorded before
  the truck enters (so problems/measured_template.toml gives entry_time = 0.3).  Its static axle
  weights are those of the half-car, 110.28 and 93.13 kN (gross 203.41 kN).
* ``influence_lines.csv``: x, IL_1..IL_3 [m, m]: the moment influence lines of the three gauges
  tabulated every 0.25 m from the FE beam (what a calibration, ``bwim calibrate``, would give).
* ``five_axle_record.csv``: t, M_1..M_3 at 400 Hz for problems/static_5axle.toml: five constant
  moving forces 55, 75, 75, 70, 70 kN on its axle geometry at 22 m/s, simulated on the FE beam
  (bridge dynamics included), 2 % noise, front axle at x = 0 at t = 0.25 s.

Run:  python scripts/make_problem_data.py
"""
from __future__ import annotations

import copy
from pathlib import Path
import tomllib

import numpy as np

import bwim
from bwim.model.bridge import Beam
from bwim.influence import from_beam
from bwim.io import write_csv
from bwim.model.measurement import add_noise
from bwim.problem import problem_from_dict

PROBLEMS = Path(__file__).resolve().parent.parent / "problems"
DATA = PROBLEMS / "data"


def padded_record(problem, lead: float, noise: float, seed: int):
    """The simulated noise-free moments with ``lead`` seconds of rest before entry, then noise."""
    rec = bwim.simulate(problem)
    fs = problem.measurement.sampling_rate
    n_lead = int(round(lead * fs))
    t = np.concatenate([rec.t[0] - (np.arange(n_lead, 0, -1) / fs), rec.t]) + lead - rec.t[0]
    m = np.vstack([np.zeros((n_lead, rec.n_sensors)), rec.moments])
    return np.round(t, 12), add_noise(m, noise, seed)


def write_moments(path, t, m):
    write_csv(path, {"t": t, **{f"M_{j + 1}": m[:, j] for j in range(m.shape[1])}})
    print(f"wrote {path} ({t.size} samples)")


def main():
    DATA.mkdir(exist_ok=True)
    with (PROBLEMS / "reference.toml").open("rb") as fh:
        ref = tomllib.load(fh)
    d = copy.deepcopy(ref)
    d["vehicle"]["speed"] = 18.0
    d["road"] = {"profile": "ISO-A", "seed": 8}
    d["measurement"] = {"sampling_rate": 250.0, "noise_level": 0.0, "noise_seed": 1}
    d["simulation"] = {"tail": 0.2}
    truck = problem_from_dict(d, source=PROBLEMS / "reference.toml")
    t, m = padded_record(truck, lead=0.3, noise=0.02, seed=20261212)
    write_moments(DATA / "measured_record.csv", t, m)

    il = from_beam(Beam(truck.bridge), truck.sensor_positions, positions=np.linspace(0.0, 30.0, 121))
    write_csv(DATA / "influence_lines.csv",
              {"x": il.positions, **{f"IL_{j + 1}": il.values[:, j] for j in range(il.values.shape[1])}})
    print(f"wrote {DATA / 'influence_lines.csv'}")

    offsets = [0.0, 3.6, 4.9, 10.9, 12.2]              # problems/static_5axle.toml's geometry
    loads = [55e3, 75e3, 75e3, 70e3, 70e3]
    five = copy.deepcopy(ref)
    five.pop("vehicle")
    five.pop("road")
    five["vehicle"] = {"speed": 22.0}
    five["forces"] = [{"offset": o, "static": w} for o, w in zip(offsets, loads)]
    five["measurement"] = {"sampling_rate": 400.0, "noise_level": 0.0, "noise_seed": 1}
    five["simulation"] = {"tail": 0.1}
    t, m = padded_record(problem_from_dict(five, source=PROBLEMS / "reference.toml"), lead=0.25,
                         noise=0.02, seed=5)
    write_moments(DATA / "five_axle_record.csv", t, m)


if __name__ == "__main__":
    main()
