"""Generate a long traffic record for benchmarks: an hour at 200 Hz, a few hundred vehicles.

The vehicles are drawn as in problems/study_population.toml: the reference half-car
(problems/reference.toml) with a random body mass (8000-26000 kg) and centre of gravity (1.4-2.9 m
behind the front axle) at a random speed (10-30 m/s); they arrive with exponential headways
(mean ``--headway`` s, at least ``--min-headway`` s), so some are on the bridge together.  The
bridge is the reference span with five gauges: axle detectors at 1 m and L - 1 m and the three
quarter points.  ``--mix F`` replaces a fraction F of the half-cars by the library's three-axle
rigid and 3S2 trucks (problems/vehicles/).

The record is simulated event by event and streamed to disk in bounded memory
(:func:`bwim.traffic.write_traffic_record`): ``measurements.csv``, ``truth.csv`` (noise-free
moments, with ``--truth``), ``vehicles.csv`` (one row a vehicle: the truth), ``summary.json`` and
``problem.toml`` (the bridge, sensors and measurement: the weighing problem of the record).
Prints the wall time, the peak memory (resource.getrusage) and the machine's load average.

Run:  python scripts/make_traffic_record.py --minutes 60 --out out/traffic_hour
"""
from __future__ import annotations

import argparse
from dataclasses import replace
import json
import os
from pathlib import Path
import resource
import sys
import time

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bwim.problem import Passage, TrafficSettings, load_problem, load_vehicle  # noqa: E402
from bwim.traffic import write_traffic_record  # noqa: E402


def draw_vehicles(base, minutes: float, seed: int, headway: float, min_headway: float,
                  mix: float, span: float) -> tuple[Passage, ...]:
    """The record's vehicles (see the module docstring), a function of the arguments only."""
    rng = np.random.default_rng(seed)
    library = [load_vehicle(ROOT / "problems" / "vehicles" / f"{n}.toml")
               for n in ("three_axle_rigid", "three_s_two")]
    duration = 60.0 * minutes
    out, entry = [], 1.0
    while True:
        speed = float(rng.uniform(10.0, 30.0))
        if rng.uniform() < mix:
            vehicle = library[int(rng.integers(len(library)))]
        else:
            vehicle = replace(base, body_mass=float(rng.uniform(8000.0, 26000.0)),
                              cg_from_front_axle=float(rng.uniform(1.4, 2.9)))
        p = Passage(speed, entry, vehicle=vehicle)
        if entry + p.crossing_duration(span) > duration:
            return tuple(out)
        out.append(p)
        entry += min_headway + float(rng.exponential(headway - min_headway))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="record length [min] (default 60)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--rate", type=float, default=200.0, help="sampling rate [Hz] (default 200)")
    ap.add_argument("--headway", type=float, default=10.0, help="mean headway [s] (default 10)")
    ap.add_argument("--min-headway", type=float, default=1.5, help="shortest headway [s] (default 1.5)")
    ap.add_argument("--mix", type=float, default=0.0, help="share of library trucks (default 0)")
    ap.add_argument("--road", default="ISO-A", help="road profile (default ISO-A)")
    ap.add_argument("--noise", type=float, default=0.02, help="noise level Ep (default 0.02)")
    ap.add_argument("--approach", type=float, default=1.0, help="approach of each event [s] (default 1)")
    ap.add_argument("--elements", type=int, default=30, help="bridge elements (default 30)")
    ap.add_argument("--seed", type=int, default=2024, help="seed of the traffic (default 2024)")
    ap.add_argument("--truth", action="store_true", help="also write truth.csv (noise-free moments)")
    args = ap.parse_args(argv)

    base = load_problem(ROOT / "problems" / "reference.toml")
    span = base.bridge.span
    passages = draw_vehicles(base.passages[0].vehicle, args.minutes, args.seed, args.headway,
                             args.min_headway, args.mix, span)
    problem = replace(base, bridge=replace(base.bridge, elements=args.elements),
                      sensor_positions=(1.0, span / 4, span / 2, 3 * span / 4, span - 1.0),
                      passages=passages, road=replace(base.road, profile=args.road, seed=args.seed),
                      measurement=replace(base.measurement, sampling_rate=args.rate,
                                          noise_level=args.noise, noise_seed=args.seed + 1),
                      traffic_record=TrafficSettings(60.0 * args.minutes, args.approach,
                                              population=f"make_traffic_record seed {args.seed}"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    done = [0]

    def progress(i, n):
        if i * 20 // n > done[0]:
            done[0] = i * 20 // n
            print(f"  {i}/{n} events, {time.perf_counter() - t0:.0f} s", flush=True)

    summary = write_traffic_record(problem, out, truth=args.truth, progress=progress)
    wall = time.perf_counter() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    load_after = os.getloadavg()
    summary.update({"minutes": args.minutes, "seed": args.seed, "road": args.road,
                    "peak_memory_MB": peak_mb, "wall_time_s": wall,
                    "load_average": [load_before[0], load_after[0]]})
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    b = problem.bridge
    (out / "problem.toml").write_text(
        f"# The weighing problem of the traffic record {out.name}: bridge, sensors, measurement\n"
        f"# (no vehicle table; the truth is vehicles.csv).\n"
        f"[bridge]\nspan = {b.span!r}\nflexural_rigidity = {b.flexural_rigidity!r}\n"
        f"mass_per_length = {b.mass_per_length!r}\ndamping_ratio = {b.damping_ratio!r}\n"
        f"elements = {b.elements}\n\n[sensors]\npositions = {list(problem.sensor_positions)}\n\n"
        f"[measurement]\nsampling_rate = {args.rate!r}\nnoise_level = {args.noise!r}\n")
    print(f"{summary['vehicles']} vehicles in {summary['events']} events "
          f"({summary['events_with_several_vehicles']} with several), {summary['samples']} samples "
          f"of {len(problem.sensor_positions)} gauges")
    print(f"wall time {wall:.1f} s (simulation {summary['simulate_time_s']:.1f} s), "
          f"peak memory {peak_mb:.0f} MB, load average {load_before[0]:.2f} -> {load_after[0]:.2f}")
    print(f"wrote {out}/measurements.csv, vehicles.csv, summary.json, problem.toml")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
