#!/usr/bin/env python
"""Benchmark of the forward crossing: the CasADi graph of bwim.model.interaction against NumPy.

Times the reference crossing (problems/reference.toml: 1713 Newmark steps of 1 ms, 60 bridge
DOFs + the 4-DOF half-car) with graph building (and compiling) reported apart from running,
median of ``--repeats`` runs, against the dense nodal NumPy implementation
(bwim.model.interaction_numpy, end to end) in the same process:

* the MX graph as built (``CrossingGraph.run``, chunks of ``bwim.model.interaction.CHUNK_STEPS``) and
  the same step in other chunk sizes;
* bwim's compiled backend (bwim.model.compiled: the chunk generated as C, compiled once into
  ``$BWIM_CACHE``, called through ctypes): ``graph.compiled().run``, and end to end through
  ``simulate_crossing`` with ``simulation.backend = "compiled"`` next to the default backend.
  Its compile time is measured first with an empty temporary ``BWIM_CACHE`` (code generation +
  the C compiler), then again on a fresh graph with the library in the cache;
* the same generated C loaded with ``casadi.external`` instead of ctypes, so the NumPy <-> CasADi
  conversion of every input and output value (which the compiled backend avoids) shows apart.

No SX variants any more: the element gather of V^T H (an index computed from x) has no SX form,
so the step does not ``expand()`` even with ``ca.solve(.., "symbolicqr")``; measured before on
the dense coupling, SX expand was ~3x slower than MX and SX JIT ~MX speed after a ~50 s gcc
compile.

BLAS runs single-threaded unless OPENBLAS_NUM_THREADS / OMP_NUM_THREADS / MKL_NUM_THREADS are
set: on these small matrices threads cost more than they give, far more on a loaded machine
(at load 5 on 2 CPUs: NumPy crossing 1.39 s threaded, 0.96 s single; simulate_crossing 193 ms
against 63 ms), and CasADi's own products are single-threaded.

Every run is interleaved with the others (one repeat of every variant, then the next repeat), so
that load from other processes affects all variants alike.  The last column is the largest
deviation from the MX result as built, over states, axle forces and moments (P and M only where
marked), each relative to its largest absolute value.

Usage:  python scripts/benchmark_forward.py [--repeats 7] [--problem problems/reference.toml]
"""
from __future__ import annotations

import os

BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
if __name__ == "__main__":          # before NumPy is imported, or it has no effect
    for _name in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(_name, "1")

import argparse
import atexit
import contextlib
import copy
import dataclasses
from pathlib import Path
import shutil
import statistics
import sys
import tempfile
import time

import casadi as ca
import numpy as np

import bwim
from bwim.model import interaction
from bwim.model.bridge import Beam
from bwim.model.compiled import CompiledCrossing, CompiledFunction, c_compiler
from bwim.model.interaction_numpy import simulate_crossing_numpy

ROOT = Path(__file__).resolve().parents[1]
BUILD_DIR = Path(tempfile.mkdtemp(prefix="bwim_benchmark_"))
atexit.register(shutil.rmtree, BUILD_DIR, True)


# ----------------------------------------------------------------------------- set-up
class Setup:
    def __init__(self, problem_path):
        self.problem = bwim.load_problem(problem_path)
        self.compiled_problem = dataclasses.replace(self.problem, simulation=dataclasses.replace(
            self.problem.simulation, backend="compiled"))
        self.beam = Beam(self.problem.bridge)
        self.grid = interaction.crossing_grid(self.problem, self.beam)
        self.inputs = interaction.crossing_inputs(self.problem, self.grid)
        self.n_steps = self.grid.n_steps

    def build_graph(self):
        """A fresh build of the crossing graph (bwim's graph cache emptied first)."""
        interaction.GRAPH_CACHE.clear()
        t = time.perf_counter()
        graph = interaction.crossing_graph(self.problem, self.grid)
        return graph, time.perf_counter() - t

    def run(self, graph):
        inp = self.inputs
        return graph.run(inp.p, inp.X, inp.road, inp.speed)


def with_chunk(graph, chunk):
    """A copy of ``graph`` that runs its crossing through another chunk Function (``run`` and
    the compiled runner read ``chunk``; ``crossing_function``, cached by structure, is not used)."""
    other = copy.copy(graph)
    other.chunk = chunk
    other._compiled = None
    return other


@contextlib.contextmanager
def chunk_steps(n):
    """``interaction.CHUNK_STEPS`` set to ``n`` (``CrossingGraph.run`` reads it at call time)."""
    saved = interaction.CHUNK_STEPS
    interaction.CHUNK_STEPS = n
    try:
        yield
    finally:
        interaction.CHUNK_STEPS = saved


# ----------------------------------------------------------------------------- variants
class Variant:
    def __init__(self, name, run, build_time, note=""):
        self.name, self.run, self.build_time, self.note = name, run, build_time, note
        self.times = []
        self.result = None


def make_variants(setup: Setup, args):
    problem, n_full = setup.problem, setup.n_steps
    default_chunk = interaction.CHUNK_STEPS
    out, skipped = [], []

    def add(name, factory):
        try:
            out.append(factory())
        except Exception as exc:       # a variant that cannot be built is reported, not fatal
            skipped.append((name, f"{type(exc).__name__}: {str(exc).splitlines()[0][:120]}"))

    out.append(Variant("numpy (dense nodal), end to end",
                       lambda: simulate_crossing_numpy(problem), 0.0))

    # MX as built; its build time is the median of several fresh builds
    builds = [setup.build_graph()[1] for _ in range(max(5, args.repeats))]
    mx_build = statistics.median(builds)

    # the compiled backend through simulate_crossing: first with an empty BWIM_CACHE, then on a
    # fresh graph with the library in the cache (code generation and a cache hit only)
    os.environ["BWIM_CACHE"] = str(BUILD_DIR / "cache")
    interaction.GRAPH_CACHE.clear()
    t = time.perf_counter()
    interaction.simulate_crossing(setup.compiled_problem)
    first_call = time.perf_counter() - t
    compile_first = interaction.crossing_graph(problem, setup.grid).compiled().compile_time
    interaction.GRAPH_CACHE.clear()
    interaction.simulate_crossing(setup.compiled_problem)
    graph = interaction.crossing_graph(problem, setup.grid)   # cached: the variants below share it
    compiled = graph.compiled()
    compile_cached = compiled.compile_time
    setup.compile_first, setup.first_call = compile_first, first_call

    out.append(Variant(f"mx as built (chunk {default_chunk})", lambda: setup.run(graph), mx_build))
    for n in (50, n_full):
        def mx_chunk(n=n):
            t = time.perf_counter()
            other = with_chunk(graph, graph.step.mapaccum(f"chunk_{n}", n))
            tb = mx_build + time.perf_counter() - t

            def run():
                with chunk_steps(n):
                    return setup.run(other)
            return Variant(f"mx chunk {n}", run, tb)
        add(f"mx chunk {n}", mx_chunk)

    out.append(Variant(f"compiled backend (chunk {default_chunk})", lambda: setup.run(compiled),
                       mx_build + compile_first,
                       f"compile {compile_first:.2f} s with an empty BWIM_CACHE, "
                       f"{compile_cached:.2f} s from the cache; first simulate_crossing "
                       f"{first_call:.2f} s"))

    def compiled_full():
        t = time.perf_counter()
        other = with_chunk(graph, graph.step.mapaccum(f"chunk_{n_full}", n_full))
        runner = CompiledCrossing(other, n_full)
        return Variant(f"compiled backend (chunk {n_full})", lambda: setup.run(runner),
                       mx_build + time.perf_counter() - t)
    add(f"compiled chunk {n_full}", compiled_full)

    out.append(Variant("simulate_crossing, backend casadi",
                       lambda: interaction.simulate_crossing(problem), mx_build))
    out.append(Variant("simulate_crossing, backend compiled",
                       lambda: interaction.simulate_crossing(setup.compiled_problem),
                       mx_build + compile_first))

    def external():
        function = CompiledFunction(graph.chunk)       # generated and compiled into BWIM_CACHE
        lib, = Path(os.environ["BWIM_CACHE"]).glob(f"{graph.chunk.name()}_*.so")
        other = with_chunk(graph, ca.external(graph.chunk.name(), str(lib)))
        return Variant(f"same C through casadi.external (chunk {default_chunk})",
                       lambda: setup.run(other), mx_build + function.compile_time)
    add("casadi.external", external)

    return out, skipped


def outputs(result):
    """(states or None, P, M) with one column a step, from a run or a simulate_* dict."""
    if isinstance(result, dict):
        return None, result["axle_forces"].T, result["moments"].T
    return tuple(np.asarray(r) for r in result)


def deviation(result, reference) -> tuple[float, bool]:
    """Largest deviation over states, P and M, each relative to its largest |value|; and
    whether the states were compared."""
    pairs = [(a, b) for a, b in zip(outputs(result), outputs(reference)) if a is not None]
    return (max(float(np.abs(a - b).max() / np.abs(b).max()) for a, b in pairs),
            len(pairs) == 3)


def blas_threads() -> str:
    return ", ".join(f"{n}={os.environ[n]}" for n in BLAS_THREAD_VARIABLES if n in os.environ) \
        or "library default"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--problem", default=str(ROOT / "problems" / "reference.toml"))
    parser.add_argument("--repeats", type=int, default=7, help="runs per variant (>= 5)")
    args = parser.parse_args(argv)
    args.repeats = max(5, args.repeats)

    setup = Setup(args.problem)
    try:
        cc = c_compiler()
    except RuntimeError:
        cc = None
    problem = Path(args.problem).resolve()      # printed relative: the README carries this line
    shown = problem.relative_to(ROOT) if problem.is_relative_to(ROOT) else Path(args.problem)
    print(f"problem {shown}: {setup.n_steps} steps of {setup.grid.time_step * 1e3:g} ms, "
          f"{setup.beam.n_dof} bridge DOFs, {setup.problem.n_axles} axles; casadi {ca.__version__}, "
          f"C compiler {Path(cc).name if cc else None}; BLAS threads {blas_threads()}; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}",
          flush=True)
    variants, skipped = make_variants(setup, args)
    for v in variants:                        # warm-up (first-call allocations) and results
        v.result = v.run()
    for _ in range(args.repeats):
        for v in variants:
            t = time.perf_counter()
            v.run()
            v.times.append(time.perf_counter() - t)

    numpy_v, mx_v = variants[0], variants[1]
    compiled_v = next(v for v in variants if v.name.startswith("compiled backend"))
    t_np, t_mx, t_c = (statistics.median(v.times) for v in (numpy_v, mx_v, compiled_v))
    print(f"\nmedian of {args.repeats} runs (interleaved); NumPy/variant > 1 means faster than NumPy\n")
    head = (f"{'variant':<50} {'build+compile [s]':>17} {'run [ms]':>9} {'us/step':>8} "
            f"{'NumPy/variant':>13} {'MX/variant':>10} {'max dev vs MX':>13}")
    print(head)
    print("-" * len(head))
    for v in variants:
        t = statistics.median(v.times)
        dev, all_outputs = deviation(v.result, mx_v.result)
        dev_s = f"{dev:.1e}" + ("" if all_outputs else " (P,M)")
        print(f"{v.name:<50} {v.build_time:>17.3f} {t * 1e3:>9.1f} {t / setup.n_steps * 1e6:>8.1f} "
              f"{t_np / t:>13.1f} {t_mx / t:>10.2f} {dev_s:>13}")
        if v.note:
            print(f"    ({v.note})")
    for name, why in skipped:
        print(f"{name:<50} skipped: {why}")
    print(f"\nload average after the runs: {' '.join(f'{x:.2f}' for x in os.getloadavg())} "
          f"({os.cpu_count()} CPUs)")
    print(f"\nreference crossing: build {mx_v.build_time:.3f} s, run {t_mx * 1e3:.1f} ms (CasADi MX) "
          f"vs NumPy {t_np * 1e3:.1f} ms: NumPy/CasADi = {t_np / t_mx:.1f}; compiled backend: "
          f"compile {setup.compile_first:.2f} s, run {t_c * 1e3:.1f} ms: NumPy/compiled = "
          f"{t_np / t_c:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
