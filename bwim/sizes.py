"""Size limits: what a run needs in memory and time, estimated from its structure before anything
is built, and the refusal of a run that cannot fit.

bwim's models are dense.  The FE beam's matrices are ``n_dof x n_dof`` (and their eigen-solution
costs ``n_dof^3``), the crossing keeps the state of every Newmark step, and Method II's recursions
carry ``n_states x n_states`` matrices through every sample, once per lambda of the grid.  A
problem whose sizes cannot fit (``bridge.elements = 1000000``: 29 TiB of dense matrices;
``measurement.sampling_rate = 1e9``: 1.7e9 Newmark steps, 16 GB taken within a minute before the
first step; ``bridge.elements = 3000``: about 8 GB and 5 minutes) is refused up front with the
estimate and the key that drives it, a :class:`SizeError` (a ValueError, so ``bwim`` prints it in
one line with exit code 2), instead of ending in a MemoryError or running for minutes to hours
without a word.

Limits (the defaults; an environment variable overrides each):

* :data:`MAX_MEMORY_BYTES` = 4 GB (``BWIM_MAX_MEMORY_GB``): the machine these were measured on
  has 23 GB shared by several processes; the reference problem peaks at 0.13 GB (simulate at
  200 Hz) to 0.23 GB (the MHE on 120 elements), Method I with 1600 elements at 1.9 GB.
* :data:`MAX_SECONDS` = 300 s (``BWIM_MAX_SECONDS``): the longest bundled runs (DP+USC and the
  MHE with GCV on the reference problem at 1 kHz, 16 s and 21 s measured) are estimated at 38 s
  and 52 s: the estimates err on the high side, by about 2.5x at small sizes, so a refused run
  would have taken minutes.

Cost model, measured on this machine (2 shared cores, one BLAS thread, Python 3.11, CasADi 3.8;
the measurements are in each constant's docstring) and deliberately simple: every cost is a
power of the size that dominates it, with the constant of the largest size measured.
"""
from __future__ import annotations

from dataclasses import dataclass
import math
import os

BASE_BYTES = 150e6
"""The interpreter with NumPy, SciPy and CasADi loaded: 105-130 MB RSS measured."""

BEAM_BYTES_PER_DOF2 = 200.0
"""Memory of the FE beam and what is built on it, per n_dof^2 [bytes]: the dense assembly, mass,
stiffness, damping and mode-shape matrices, the eigen-solver's copies, the crossing graph's modal
table, Method I's influence-line table.  Measured peak RSS above the base: simulate 174 B (n_dof
1600, 2400) and 126 B (3200); Method I with the FE line 169 B (3200)."""

EIGEN_SECONDS_PER_DOF3 = 4e-10
"""The beam's generalised eigen-solution (and Method I's solve), per n_dof^3 [s]: 2.0 s at n_dof
1600, 6.6 s at 2400, 9.8 s at 3200; Method I with the FE line 8.4 s at 3200."""

GRAPH_SECONDS_PER_DOF2 = 3e-6
"""Building the crossing's CasADi graph, per n_dof^2 [s]: 2.2 s at n_dof 800, 6.2 s at 1600,
18 s at 2400, 21 s at 3200."""

STEP_SECONDS_PER_DOF2 = 2e-9
STEP_SECONDS_BASE = 1e-4
"""One Newmark step [s]: ``STEP_SECONDS_BASE + STEP_SECONDS_PER_DOF2 n_dof^2``; 96-121 us at
n_dof 64, 1.3 ms at 800, 5.5 ms at 1600, 15 ms at 2400 and 3200."""

STEP_BYTES_PER_DOF = 8 * 12
"""What the crossing keeps per Newmark step and DOF [bytes]: the state (displacement, velocity,
acceleration) in chunks and joined, the nodal R and R'; 5.4 kB a step measured at 64 DOFs
(a 90 s tail: 92 000 steps, +486 MB)."""

STAGE_SECONDS_PER_STATE2 = 5e-8
STAGE_SECONDS_BASE = 1e-4
"""One sample of one DP pass of Method II (Riccati recursion, influence trace) [s]:
``STAGE_SECONDS_BASE + STAGE_SECONDS_PER_STATE2 n_states^2``.  Measured over GCV's 25 lambdas
plus the final solve on 344 samples: 9.3 s at 120 states, 27.6 s at 240, 103 s at 480 (5.4e-8
and 5.0e-8 per state^2 at the larger two)."""

MHE_PASSES_PER_OVERLAP = 2.0
"""The MHE's window solves, in DP passes, per window covering a sample (W / step, 5 by
default): 4.4 s, 14 s and 39 s over 344 samples at 120, 240, 480 states, about 10 passes."""

CSV_BYTES_PER_FILE_BYTE = 8.0
CSV_SECONDS_PER_FILE_BYTE = 7e-8
"""Reading a CSV file (rows as text, then floats): 580 MB peak and 5.2 s for a 75 MB file of
1e6 rows x 4 columns."""

MAX_MEMORY_BYTES = 4e9
"""Default memory limit of one run [bytes] (``BWIM_MAX_MEMORY_GB`` overrides it)."""

MAX_SECONDS = 300.0
"""Default time limit of one run [s] (``BWIM_MAX_SECONDS`` overrides it)."""


class SizeError(ValueError):
    """A run whose estimated memory or time is over the limits (:func:`limits`)."""


@dataclass(frozen=True)
class Cost:
    """Estimated peak memory [bytes] and wall time [s] of a run on this machine."""

    memory_bytes: float
    seconds: float

    def __add__(self, other: "Cost") -> "Cost":
        return Cost(self.memory_bytes + other.memory_bytes, self.seconds + other.seconds)


def limits() -> tuple[float, float]:
    """(memory [bytes], time [s]) a run may take: the defaults or ``BWIM_MAX_MEMORY_GB`` and
    ``BWIM_MAX_SECONDS`` from the environment."""
    out = []
    for var, default, scale in (("BWIM_MAX_MEMORY_GB", MAX_MEMORY_BYTES, 1e9),
                                ("BWIM_MAX_SECONDS", MAX_SECONDS, 1.0)):
        text = os.environ.get(var)
        if text is None:
            out.append(default)
            continue
        try:
            value = float(text) * scale
        except ValueError:
            value = math.nan
        if not value > 0:
            raise SizeError(f"environment variable {var} must be a positive number, got {text!r}")
        out.append(value)
    return out[0], out[1]


def _number(v: float) -> str:
    return f"{v:.2g}" if v < 10 else f"{v:.0f}" if v < 1e4 else f"{v:.2g}"


def format_bytes(n: float) -> str:
    """``n`` bytes as "3.2 GB", "800 TB", ..."""
    for unit, size in (("PB", 1e15), ("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= size:
            return f"{_number(n / size)} {unit}"
    return f"{_number(n / 1e3)} kB"


def format_seconds(s: float) -> str:
    """``s`` seconds as "40 s", "12 min", "3.5 h", "21 days", "100 years"."""
    for unit, size, below in (("s", 1, 120), ("min", 60, 7200), ("h", 3600, 3 * 86400),
                              ("days", 86400, 730 * 86400)):
        if s < below:
            return f"{_number(s / size)} {unit}"
    return f"{_number(s / (365 * 86400))} years"


def check(cost: Cost, what: str, advice: str) -> Cost:
    """Raise :class:`SizeError` if ``cost`` is over the limits: "``what`` needs about ... of
    memory and ... on this machine, over the limit of ...; ``advice``"."""
    max_bytes, max_seconds = limits()
    over = []
    if not cost.memory_bytes <= max_bytes:
        over.append(f"the memory limit of {format_bytes(max_bytes)} (BWIM_MAX_MEMORY_GB)")
    if not cost.seconds <= max_seconds:
        over.append(f"the time limit of {format_seconds(max_seconds)} (BWIM_MAX_SECONDS)")
    if over:
        raise SizeError(f"{what} needs about {format_bytes(cost.memory_bytes)} of memory and "
                        f"{format_seconds(cost.seconds)} on this machine, over {' and '.join(over)}; "
                        f"{advice}")
    return cost


# ---------------------------------------------------------------------------- the structures
def beam_dofs(bridge) -> int:
    """DOFs of the FE beam of ``bridge`` (:class:`~bwim.model.bridge.BridgeParameters`) without
    assembling it: two a node, less the translations held by rigid supports."""
    rigid = sum(math.isinf(k) for k in bridge.support_vertical_stiffness)
    return 2 * (int(bridge.elements) + 1) - rigid


def beam_cost(bridge) -> Cost:
    """The FE beam's dense matrices and their eigen-solution."""
    n = float(beam_dofs(bridge))
    return Cost(BASE_BYTES + BEAM_BYTES_PER_DOF2 * n**2, EIGEN_SECONDS_PER_DOF3 * n**3)


def check_beam(bridge) -> Cost:
    """Refuse a beam whose dense FE model cannot fit (before anything is assembled)."""
    n = beam_dofs(bridge)
    return check(beam_cost(bridge), f"bridge.elements = {bridge.elements}: the FE beam of {n} DOFs "
                 f"(dense {n} x {n} matrices and their eigen-solution)",
                 "use fewer elements (30 resolve the first modes of a simple span)")


def simulation_cost(bridge, n_steps: int, n_vehicle_dofs: int, n_axles: int, n_sensors: int) -> Cost:
    """A crossing of ``n_steps`` Newmark steps: the beam, its graph and the steps."""
    n_b = float(beam_dofs(bridge))
    n = n_b + n_vehicle_dofs
    steps = float(n_steps) + 1
    per_step = STEP_BYTES_PER_DOF * n + 8 * (6 * n_axles + 2 * n_sensors + 2)
    return beam_cost(bridge) + Cost(steps * per_step, GRAPH_SECONDS_PER_DOF2 * n_b**2
                                    + steps * (STEP_SECONDS_BASE + STEP_SECONDS_PER_DOF2 * n**2))


def check_simulation(problem, time_step: float, n_steps: int) -> Cost:
    """Refuse a crossing of ``problem`` whose steps, state or beam cannot fit (the grid of
    :func:`bwim.model.interaction.crossing_grid`, before the beam is assembled)."""
    n_v = sum(p.vehicle.n_dof for p in problem.passages if p.vehicle is not None)
    cost = simulation_cost(problem.bridge, n_steps, n_v, problem.n_axles, len(problem.sensor_positions))
    fs = problem.measurement.sampling_rate
    duration = n_steps * time_step
    return check(cost, f"simulate: {_number(n_steps)} Newmark steps of {time_step:.3g} s ({duration:.3g} s "
                 f"sampled at measurement.sampling_rate = {fs:g} Hz) on {beam_dofs(problem.bridge)} "
                 f"bridge DOFs (bridge.elements = {problem.bridge.elements})",
                 "lower measurement.sampling_rate, simulation.tail or bridge.elements")


def method_two_cost(bridge, n_samples: int, n_states: int, n_axles: int, passes: float) -> Cost:
    """Method II over ``n_samples`` on a model of ``n_states``, ``passes`` DP passes."""
    s = float(n_states)
    memory = 8 * 12 * s**2 + n_samples * 8 * s * (3 * n_axles + 2)
    seconds = n_samples * passes * (STAGE_SECONDS_BASE + STAGE_SECONDS_PER_STATE2 * s**2)
    return beam_cost(bridge) + Cost(memory, seconds)


def check_method_two(problem, n_samples: int, settings, method: str) -> Cost:
    """Refuse a Method II run (DP, DP+USC, MHE) that cannot fit, before its model is built.

    ``settings`` (:class:`~bwim.estimators.settings.MethodTwoSettings`) give the model's states
    (2 x the modes kept, or 2 x the FE DOFs for ``modes = 0``) and the passes: one a lambda of
    the grid when lambda is chosen by GCV or the L-curve, two for the final solve, and for the
    MHE :data:`MHE_PASSES_PER_OVERLAP` per window covering a sample (W / step when both are
    given in samples, else the default 5).
    """
    n_dof = beam_dofs(problem.bridge)
    modes = int(settings.modes)
    n_states = 2 * (min(modes, n_dof) if modes > 0 else n_dof)
    grid = len(settings.lambda_grid) if isinstance(settings.regularization, str) else 0
    passes = grid + 2.0
    if method == "mhe":
        window, step = getattr(settings, "window", None), getattr(settings, "step", None)
        overlap = window / step if isinstance(window, int) and isinstance(step, int) else 5.0
        passes += MHE_PASSES_PER_OVERLAP * overlap
    cost = method_two_cost(problem.bridge, n_samples, n_states, problem.n_axles, passes)
    model = f"modes = {modes}" if modes > 0 else "modes = 0: every FE DOF"
    how = f"{grid} lambdas of the grid ({settings.regularization})" if grid else "a given lambda"
    return check(cost, f"identify ({method}): {_number(n_samples)} samples on a model of {n_states} states "
                 f"({model}, bridge.elements = {problem.bridge.elements}) with {how}",
                 "keep fewer modes (--modes 10), use fewer elements, give lambda (--lambda 0.01) "
                 "or a lower sampling rate")


def check_csv_file(path, what: str) -> Cost:
    """Refuse a CSV file too large to read (its size on disk, before it is opened)."""
    size = float(os.path.getsize(path))
    cost = Cost(BASE_BYTES + CSV_BYTES_PER_FILE_BYTE * size, CSV_SECONDS_PER_FILE_BYTE * size)
    from bwim.validation import shorten

    return check(cost, f"reading {what} {shorten(str(path))} ({format_bytes(size)})", "give a shorter record")
