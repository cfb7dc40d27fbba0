"""Method I on one record: Ipopt against CasADi's sqpmethod (and its QP solvers).

Simulates the problem's crossing (default problems/reference.toml) once, then identifies the
static axle weights (Eq. 3.58) with each solver and prints the weights, the error against the
static axle loads (Eq. 3.88), the distance to numpy.linalg.lstsq of the same problem (the exact
answer while no bound is active), the iterations, the build time and the median solve time.

Run:  python scripts/compare_solvers_static.py [--problem problems/reference.toml]
          [--repeats 50] [--noise 0.05]
"""
from __future__ import annotations

import argparse
from dataclasses import replace
import statistics
import sys
import time

import numpy as np

import bwim
from bwim.estimators import static
from bwim.scoring import weight_error_percent

CONFIGS = [
    ("ipopt", dict(solver="ipopt")),
    ("sqpmethod + qrqp", dict(solver="sqpmethod", qpsol="qrqp")),
    ("sqpmethod + osqp", dict(solver="sqpmethod", qpsol="osqp")),
    ("sqpmethod BFGS + qrqp", dict(solver="sqpmethod", qpsol="qrqp",
                                   solver_options={"hessian_approximation": "limited-memory"})),
]


def lstsq_weights(problem, record) -> np.ndarray:
    """The unbounded least-squares weights with B = I, by numpy."""
    data = static.prepare(problem, record)
    nt, k, n = data.influence_matrix.shape
    return np.linalg.lstsq(data.influence_matrix.reshape(nt * k, n), data.measured.ravel(), rcond=None)[0]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", default="problems/reference.toml")
    parser.add_argument("--repeats", type=int, default=50, help="solves timed per solver")
    parser.add_argument("--noise", type=float, default=None, help="noise level Ep (default: the problem's)")
    args = parser.parse_args(argv)

    problem = bwim.load_problem(args.problem)
    if args.noise is not None:
        problem = replace(problem, measurement=replace(problem.measurement, noise_level=args.noise))
    record = bwim.simulate(problem)
    truth = record.static_axle_loads
    reference = lstsq_weights(problem, record)
    print(f"{args.problem}: {record.n_samples} samples, {record.n_sensors} sensors, "
          f"{problem.n_axles} axles, noise {problem.measurement.noise_level:g}")
    print(f"static axle loads  [kN]: {', '.join(f'{w / 1e3:.4f}' for w in truth)}")
    print(f"numpy lstsq        [kN]: {', '.join(f'{w / 1e3:.4f}' for w in reference)}")
    print()
    ww, we = max(14, 10 * problem.n_axles + 2), max(28, 8 * problem.n_axles + 10)
    head = (f"{'solver':<24}{'weights [kN]':<{ww}}{'errors (axles, gross) [%]':<{we}}{'|w-lstsq|/|w|':>14}"
            f"{'iter':>6}{'build [ms]':>12}{'median solve [ms]':>19}  status")
    print(head)
    print("-" * len(head))
    for name, opts in CONFIGS:
        static.SOLVER_CACHE.clear()
        try:
            est = static.identify_static(problem, record, **opts)
        except bwim.SolveError as exc:
            print(f"{name:<24}failed: {exc}")
            continue
        times, solve_times = [], []
        for _ in range(args.repeats):        # the built solver is reused: data only
            t0 = time.perf_counter()
            solve_times.append(static.identify_static(problem, record, **opts).time_s)
            times.append(time.perf_counter() - t0)
        err = weight_error_percent(est.axle_weights, truth)
        dist = np.linalg.norm(est.axle_weights - reference) / np.linalg.norm(reference)
        print(f"{name:<24}{', '.join(f'{w / 1e3:.4f}' for w in est.axle_weights):<{ww}}"
              f"{', '.join(f'{e:+.3f}' for e in err):<{we}}{dist:>14.1e}{est.iterations:>6d}"
              f"{1e3 * est.info['build_time_s']:>12.1f}{1e3 * statistics.median(solve_times):>19.2f}"
              f"  {est.solver_status}")
        print(f"{'':<24}(median of identify_static, data preparation included: "
              f"{1e3 * statistics.median(times):.2f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
