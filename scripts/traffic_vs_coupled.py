"""The traffic record (events, bridge state carried between them) against one coupled crossing.

Four vehicles (a two-axle truck; a 3S2 and a two-axle truck on the bridge together; a three-axle
rigid) as a traffic record (bwim.traffic) and as one coupled crossing of all four
(bwim.model.interaction, the [[vehicles]] path).  Prints the largest moment difference relative
to the peak moment: on a smooth road (exact up to rounding), and on ISO-A and ISO-B roads (one
stored profile for both runs) for several approach lengths: there a vehicle of the one crossing
has driven the road since its start, one of the traffic record since its event's approach,
so its body vibrates differently when it reaches the bridge (the library's 3S2 body modes are
0.3 % damped: no approach forgets its history).  Also the sum of two separate crossings against
the record of both, 11.5 s apart.

Run:  python scripts/traffic_vs_coupled.py
"""
from __future__ import annotations

from dataclasses import replace
import os
from pathlib import Path
import sys
import tempfile

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bwim.model.interaction import simulate_crossing  # noqa: E402
from bwim.model.road import iso8608_road  # noqa: E402
from bwim.problem import problem_from_dict  # noqa: E402
from bwim.traffic import simulate_traffic, traffic_events  # noqa: E402


def problem(vehicles, duration, road="smooth", approach=0.0):
    v = [{"file": f"vehicles/{n}.toml", "speed": s, "entry_time": e} for n, s, e in vehicles]
    return problem_from_dict({
        "bridge": {"span": 30.0, "flexural_rigidity": 1.274916e11, "mass_per_length": 12000.0,
                   "damping_ratio": 0.02, "elements": 10},
        "traffic": {"duration": duration, "approach": approach, "vehicles": v},
        "road": {"profile": road, "seed": 1}, "sensors": {"positions": [7.5, 15.0, 22.5]},
        "measurement": {"sampling_rate": 200.0}}, source=ROOT / "problems" / "x.toml")


def crossing(p, passages, tail=0.0):
    c = simulate_crossing(replace(p, passages=tuple(passages), traffic_record=None,
                                  simulation=replace(p.simulation, tail=tail)))
    idx = np.arange(0, c["grid"].n_steps + 1, c["grid"].substeps)
    return int(round(c["t"][0] * 200)), c["moments"][idx]


def per_event(p, record, i0, m):
    d = np.abs(record.moments[i0:i0 + len(m)] - m).max(axis=1) / np.abs(m).max()
    return [float(d[max(e.start_sample - i0, 0):e.end_sample - i0 + 1].max()) for e in traffic_events(p)]


def main() -> int:
    print(f"load average {os.getloadavg()[0]:.2f}")
    four = [("two_axle", 20.0, 0.5), ("three_s_two", 22.0, 8.0), ("two_axle", 22.0, 9.2),
            ("three_axle_rigid", 15.0, 15.0)]
    p = problem(four, 20.0)
    rec = simulate_traffic(p)
    i0, m = crossing(p, p.passages)
    print(f"smooth road: max |traffic - one coupled crossing| / peak = "
          f"{np.abs(rec.moments[i0:i0 + len(m)] - m).max() / np.abs(m).max():.2e}")
    with tempfile.TemporaryDirectory() as tmp:
        for cls in ("A", "B"):
            road = iso8608_road(cls, 3, -600.0, 600.0)
            path = Path(tmp) / f"iso_{cls}.csv"
            np.savetxt(path, np.column_stack([road.x, road.r]), delimiter=",", header="x,r", comments="")
            for approach in (0.0, 1.0, 2.0, 4.0):
                q = problem(four, 20.0, road=str(path), approach=approach)
                i0, m = crossing(q, q.passages)
                d = per_event(q, simulate_traffic(q), i0, m)
                print(f"ISO-{cls}, approach {approach:.0f} s: max difference / peak per event "
                      + ", ".join(f"{x:.2e}" for x in d))
    two = problem([("two_axle", 20.0, 0.5), ("three_s_two", 25.0, 12.0)], 16.0)
    rec = simulate_traffic(two)
    total = np.zeros_like(rec.moments)
    for passages, tail in ((two.passages[:1], 15.0), (two.passages[1:], 3.0)):
        i, m = crossing(two, passages, tail)
        total[i:i + len(m)] += m[:total.shape[0] - i]
    print(f"two vehicles 11.5 s apart: max |record - sum of separate crossings| / peak = "
          f"{np.abs(rec.moments - total).max() / np.abs(rec.moments).max():.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
