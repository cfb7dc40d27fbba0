#!/usr/bin/env python
"""Benchmark of the forward path: ``bwim.simulate`` end to end against a careful NumPy loop.

Times the reference crossing (problems/reference.toml: 1713 Newmark steps of 1 ms, 60 bridge
DOFs + the 4-DOF half-car), medians of ``--repeats`` runs interleaved (one run of every variant,
then the next), against the baseline run in the same process:

* **baseline**: ``scripts/careful_numpy_crossing.py``, the same model and time integration as
  bwim (modal bridge with every mode, Woodbury for the moving axles, shapes and road forcing
  computed for every step before the loop, no allocation in the loop), set-up included; it
  agrees with bwim's crossing to round-off (deviation column; held to 1e-10 by
  tests/test_careful_numpy_crossing.py);
* ``bwim.simulate(problem)`` end to end (crossing, packaging, measurement: the Record) with the
  default backend ("auto": compiled once the library is built) and with ``backend = "casadi"``
  (the MX graph);
* the integration alone, compiled and MX (``CrossingGraph.compiled().run``, ``CrossingGraph.run``);
* bwim's dense nodal NumPy implementation (bwim.model.interaction_numpy: coupled matrices
  assembled and solved densely every step), the baseline of earlier versions of this script.

Cold first calls are measured in fresh interpreters (``sys.executable``; every in-process cache
empty, imports timed apart) with ``BWIM_CACHE`` an empty temporary folder (the compiled library
absent: the first call runs the MX graph while the library compiles in the background), then
with the library that run left there (present), and with ``backend = "casadi"``.

BLAS runs single-threaded unless OPENBLAS_NUM_THREADS / OMP_NUM_THREADS / MKL_NUM_THREADS are
set: on these small matrices threads cost more than they give, most of all on a loaded machine.
The machine's load average is printed before and after the runs: the ratios, measured in one
run, are what to compare between machines or loads.

Usage:  python scripts/benchmark_forward.py [--repeats 7] [--problem problems/reference.toml]
"""
from __future__ import annotations

import os

BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
if __name__ == "__main__":          # before NumPy is imported, or it has no effect
    for _name in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(_name, "1")

import argparse
import dataclasses
import json
from pathlib import Path
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import casadi as ca
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import bwim  # noqa: E402
import careful_numpy_crossing as careful  # noqa: E402
from bwim.model import interaction  # noqa: E402
from bwim.model.compiled import find_c_compiler  # noqa: E402
from bwim.model.interaction_numpy import simulate_crossing_numpy  # noqa: E402

WARM_LIMIT_S = 0.010
RATIO_LIMIT = 20.0
COLD_LIMIT_S = 1.5

COLD_CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import bwim
from bwim.model import interaction
t1 = time.perf_counter()
problem = bwim.load_problem(sys.argv[1])
if sys.argv[2] != "auto":
    import dataclasses
    problem = dataclasses.replace(problem, simulation=dataclasses.replace(problem.simulation,
                                                                          backend=sys.argv[2]))
t2 = time.perf_counter()
record = bwim.simulate(problem)
t3 = time.perf_counter()
out = {"import_s": t1 - t0, "first_call_s": t3 - t2, "backend": record.info["backend"]}
if sys.argv[2] == "auto":
    graph = interaction.crossing_graph(problem, interaction.crossing_grid(
        problem, interaction.beam_for(problem.bridge)))
    graph.compiled().function.wait()
    out["library_ready_s"] = time.perf_counter() - t2
    t4 = time.perf_counter()
    second = bwim.simulate(problem)
    out["second_call_s"] = time.perf_counter() - t4
    out["second_backend"] = second.info["backend"]
print(json.dumps(out))
"""


def cold_call(problem_path: str, cache: Path, backend: str = "auto") -> dict:
    """The first ``bwim.simulate`` in a fresh interpreter with ``BWIM_CACHE=cache``."""
    env = dict(os.environ, BWIM_CACHE=str(cache))
    proc = subprocess.run([sys.executable, "-c", COLD_CHILD, problem_path, backend], env=env,
                          capture_output=True, text=True, cwd=ROOT, timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"cold run failed: {proc.stderr.strip()[-800:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


class Variant:
    def __init__(self, name, run, outputs):
        self.name, self.run, self.outputs = name, run, outputs
        self.times = []
        self.result = None


def with_backend(problem, backend):
    return dataclasses.replace(problem, simulation=dataclasses.replace(problem.simulation,
                                                                       backend=backend))


def make_variants(problem):
    beam = interaction.beam_for(problem.bridge)
    grid = interaction.crossing_grid(problem, beam)
    inputs = interaction.crossing_inputs(problem, grid)
    graph = interaction.crossing_graph(problem, grid)
    compiled = graph.compiled() if find_c_compiler() else None       # waits for the library
    casadi_problem = with_backend(problem, "casadi")

    def record_outputs(record):
        return record.axle_forces, record.moments

    def run_outputs(result):
        return result[1].T, result[2].T

    out = [Variant("careful NumPy loop (baseline), end to end", lambda: careful.simulate(problem),
                   lambda r: (r[1], r[2])),
           Variant("bwim.simulate, default backend", lambda: bwim.simulate(problem), record_outputs),
           Variant("bwim.simulate, backend casadi (MX graph)", lambda: bwim.simulate(casadi_problem),
                   record_outputs)]
    if compiled is not None:
        out.append(Variant("integration only: compiled chunk",
                           lambda: compiled.run(inputs.p, inputs.X, inputs.road, inputs.speed),
                           run_outputs))
    out += [Variant("integration only: MX graph",
                    lambda: graph.run(inputs.p, inputs.X, inputs.road, inputs.speed), run_outputs),
            Variant("bwim dense nodal NumPy (interaction_numpy)",
                    lambda: simulate_crossing_numpy(problem), lambda r: (r["axle_forces"], r["moments"]))]
    return out, grid


def deviation(outputs, reference) -> float:
    """Largest deviation of axle forces and moments, each relative to its largest |value|."""
    return max(float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max())
               for a, b in zip(outputs, reference))


def blas_threads() -> str:
    return ", ".join(f"{n}={os.environ[n]}" for n in BLAS_THREAD_VARIABLES if n in os.environ) \
        or "library default"


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--problem", default=str(ROOT / "problems" / "reference.toml"))
    parser.add_argument("--repeats", type=int, default=7, help="runs per variant (>= 5)")
    args = parser.parse_args(argv)
    args.repeats = max(5, args.repeats)
    problem = bwim.load_problem(args.problem)
    path = Path(args.problem).resolve()      # printed relative: the README carries this line
    shown = path.relative_to(ROOT) if path.is_relative_to(ROOT) else Path(args.problem)
    cc = find_c_compiler()
    beam = interaction.beam_for(problem.bridge)
    n_steps = interaction.crossing_grid(problem, beam).n_steps
    print(f"{time.strftime('%Y-%m-%d')}, problem {shown}: {n_steps} steps, {beam.n_dof} bridge DOFs, "
          f"{problem.n_axles} axles; "
          f"casadi {ca.__version__}, numpy {np.__version__}, C compiler "
          f"{Path(cc).name if cc else None}; BLAS threads {blas_threads()}; {os.cpu_count()} CPUs; "
          f"load average {load()}", flush=True)

    # ---- cold: fresh interpreters, every in-process cache empty
    cache = Path(tempfile.mkdtemp(prefix="bwim_benchmark_cache_"))
    try:
        absent = cold_call(str(path), cache)
        present = cold_call(str(path), cache)
        mx = cold_call(str(path), cache, "casadi")
    finally:
        shutil.rmtree(cache, ignore_errors=True)

    # ---- warm: interleaved repeats in this process
    variants, grid = make_variants(problem)
    for v in variants:                        # warm-up (graphs, first-call allocations), results
        v.result = v.outputs(v.run())
    for _ in range(args.repeats):
        for v in variants:
            t = time.perf_counter()
            v.run()
            v.times.append(time.perf_counter() - t)
    base = variants[0]
    t_base = statistics.median(base.times)
    print(f"\nwarm: median of {args.repeats} runs (interleaved); baseline/variant > 1 means faster "
          f"than the careful NumPy loop\n")
    head = (f"{'variant':<46} {'median [ms]':>11} {'us/step':>8} {'baseline/variant':>16} "
            f"{'max dev vs baseline':>19}")
    print(head)
    print("-" * len(head))
    for v in variants:
        t = statistics.median(v.times)
        print(f"{v.name:<46} {t * 1e3:>11.2f} {t / grid.n_steps * 1e6:>8.2f} {t_base / t:>16.1f} "
              f"{deviation(v.result, base.result):>19.1e}")
    default = variants[1]
    t_default = statistics.median(default.times)
    print(f"\nload average after the runs: {load()}")

    print("\ncold first call of bwim.simulate in a fresh interpreter (in-process caches empty; "
          "import of bwim apart):")
    print(f"  default backend, library absent (empty BWIM_CACHE): {absent['first_call_s']:.3f} s "
          f"({absent['backend']}; import {absent['import_s']:.2f} s); the library was ready "
          f"{absent['library_ready_s']:.2f} s after the call began, the next call "
          f"{absent['second_call_s'] * 1e3:.1f} ms ({absent['second_backend']})")
    print(f"  default backend, library present:                   {present['first_call_s']:.3f} s "
          f"({present['backend']}; import {present['import_s']:.2f} s)")
    print(f"  backend casadi:                                     {mx['first_call_s']:.3f} s "
          f"({mx['backend']})")

    cold = max(absent["first_call_s"], present["first_call_s"])
    ratio = t_base / t_default

    def verdict(ok):
        return "met" if ok else "NOT met"

    print(f"\ntargets of the forward path, load average {load()}:")
    print(f"  warm bwim.simulate {t_default * 1e3:.2f} ms <= {WARM_LIMIT_S * 1e3:.0f} ms: "
          f"{verdict(t_default <= WARM_LIMIT_S)}")
    print(f"  careful NumPy loop / bwim.simulate = {t_base * 1e3:.1f} / {t_default * 1e3:.2f} = "
          f"{ratio:.1f} >= {RATIO_LIMIT:.0f}: {verdict(ratio >= RATIO_LIMIT)}")
    print(f"  cold first call {cold:.3f} s (the slower of library absent / present) <= "
          f"{COLD_LIMIT_S} s: {verdict(cold <= COLD_LIMIT_S)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
