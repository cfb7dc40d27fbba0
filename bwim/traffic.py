"""Continuous traffic records: vehicles grouped into events, the bridge vibrating freely between.

A traffic problem (``[traffic]``, :class:`bwim.problem.TrafficSettings`) is a record of
``duration`` seconds from t = 0, sampled at ``t_n = n / fs``, with many vehicles.  It is simulated
event by event:

* **Events.** Each vehicle occupies the samples from ``approach`` before its front axle reaches
  x = 0 (rounded down to a sample) to the first sample at which its rear axle has left x = L.
  Vehicles whose sample windows overlap are one event and are coupled with the bridge in one
  crossing (Section 3.2.5, :mod:`bwim.model.interaction`, the multi-passage path of
  ``[[vehicles]]``): two vehicles on the bridge at once are one event.  Every vehicle starts its
  event on the approach in static equilibrium on the road, as in the ordinary crossing.
* **The bridge state is carried** from one event to the next (exact, not a superposition): the
  modal displacement, velocity and acceleration at an event's last step propagate through the
  gap by the same Newmark recursion the crossing uses (with no axle on the span the bridge's
  modes are uncoupled and free), and the next event starts from them.  On a smooth road the
  record therefore equals one coupled crossing of all the vehicles to rounding (measured in the
  tests); on a rough road the only difference is that a vehicle starts its event at rest on the
  road instead of having driven the road since t = 0.
* **Noise** is the chapter's ``Z + Ep std(Z) N(0,1)`` per gauge (:mod:`bwim.model.measurement`),
  added once over the whole record: ``std(Z)`` is the standard deviation of that gauge's
  noise-free moments over the **whole record** (gaps included), the draws from
  ``default_rng(noise_seed)`` row by row, so a record written in chunks
  (:func:`write_traffic_record`) has the same noise as one built in memory (:func:`simulate_traffic`).

The events run through the cached CasADi graph of :mod:`bwim.model.interaction` (its chunk
Function, from the carried state); ``simulation.backend`` is not used here.

The truth of a traffic record is a table of vehicles (:class:`TrafficVehicle`,
:func:`write_vehicles` / :func:`read_vehicles`: ``vehicles.csv``) and the noise-free moments.
"""
from __future__ import annotations

from contextlib import ExitStack
import csv
from dataclasses import dataclass, replace
import math
from pathlib import Path
import tempfile
import time

import numpy as np

from bwim.problem import Problem

GAP_BLOCK = 4096
"""Samples of free vibration computed at once between events (bounds the memory of a gap)."""


# --------------------------------------------------------------------------- the vehicles table
@dataclass(frozen=True)
class TrafficVehicle:
    """One vehicle of a traffic record (a row of ``vehicles.csv``).

    vehicle : number, 1 first (order of entry).
    entry_time : time at which the front axle is at x = 0 [s], in the record's time.
    speed : [m/s].
    axle_weights : static axle loads N_i [N] (Eq. 3.43 or the vehicle's static solution).
    spacings : gap from each axle to the next, front first [m].
    event : the simulated event it belongs to (1 first); 0 when unknown.
    """

    vehicle: int
    entry_time: float
    speed: float
    axle_weights: tuple[float, ...]
    spacings: tuple[float, ...]
    event: int = 0

    def __post_init__(self):
        if len(self.spacings) != len(self.axle_weights) - 1:
            raise ValueError(f"vehicle {self.vehicle}: {len(self.axle_weights)} axle weights need "
                             f"{len(self.axle_weights) - 1} spacings, got {len(self.spacings)}")

    @property
    def axles(self) -> int:
        return len(self.axle_weights)

    @property
    def gross_weight(self) -> float:
        """Sum of the static axle loads [N]."""
        return float(np.sum(self.axle_weights))


def vehicle_columns(max_axles: int) -> list[str]:
    """The columns of ``vehicles.csv`` for vehicles of at most ``max_axles`` axles: ``vehicle,
    entry_time_s, speed_m_s, axles, gross_weight_N, axle_weight_1_N..axle_weight_K_N,
    spacing_1_m..spacing_{K-1}_m, event`` (the traffic log's order)."""
    return (["vehicle", "entry_time_s", "speed_m_s", "axles", "gross_weight_N"]
            + [f"axle_weight_{i + 1}_N" for i in range(max_axles)]
            + [f"spacing_{i + 1}_m" for i in range(max_axles - 1)] + ["event"])


def write_vehicles(path, vehicles) -> Path:
    """Write ``vehicles.csv`` (:func:`vehicle_columns`; cells empty where a vehicle has fewer
    axles), full double precision, atomically."""
    from bwim.io import replacing

    vehicles = list(vehicles)
    k = max((v.axles for v in vehicles), default=1)
    with replacing(path) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(vehicle_columns(k))
            for v in vehicles:
                weights = [repr(float(x)) for x in v.axle_weights] + [""] * (k - v.axles)
                spacings = [repr(float(x)) for x in v.spacings] + [""] * (k - v.axles)
                w.writerow([v.vehicle, repr(v.entry_time), repr(v.speed), v.axles,
                            repr(v.gross_weight), *weights, *spacings, v.event])
    return Path(path)


def read_vehicles(path) -> tuple[TrafficVehicle, ...]:
    """Read a ``vehicles.csv`` as :func:`write_vehicles` writes it; a ValueError naming the file,
    line and column otherwise."""
    from bwim.validation import check_input_file

    path = Path(path)
    label = f"vehicles file {path}"
    check_input_file(path, label)
    with path.open(newline="", encoding="utf-8-sig") as fh:
        rows = [r for r in csv.reader(fh) if any(c.strip() for c in r)]
    if not rows:
        raise ValueError(f"{label} is empty")
    header = [c.strip() for c in rows[0]]
    for col in ("vehicle", "entry_time_s", "speed_m_s", "axles"):
        if col not in header:
            raise ValueError(f"{label}: missing column {col!r}")
    out = []
    for line, row in enumerate(rows[1:], start=2):
        cell = dict(zip(header, (c.strip() for c in row)))

        def num(name, kind=float):
            try:
                return kind(cell[name])
            except (KeyError, ValueError):
                raise ValueError(f"{label}: line {line}, column {name!r}: "
                                 f"{cell.get(name, '')!r} is not a number") from None

        n = num("axles", int)
        out.append(TrafficVehicle(
            vehicle=num("vehicle", int), entry_time=num("entry_time_s"), speed=num("speed_m_s"),
            axle_weights=tuple(num(f"axle_weight_{i + 1}_N") for i in range(n)),
            spacings=tuple(num(f"spacing_{i + 1}_m") for i in range(n - 1)),
            event=num("event", int) if cell.get("event") else 0))
    return tuple(out)


# --------------------------------------------------------------------------- events
@dataclass(frozen=True)
class TrafficEvent:
    """Vehicles simulated together: ``passages`` (indices into the problem's), over the record's
    samples ``start_sample`` .. ``end_sample`` (inclusive; t = n / fs)."""

    index: int
    passages: tuple[int, ...]
    start_sample: int
    end_sample: int


def n_record_samples(problem: Problem) -> int:
    """Samples of the traffic record: t_n = n / fs for n = 0 .. ceil(duration fs)."""
    fs = problem.measurement.sampling_rate
    return math.ceil(problem.traffic_record.duration * fs - 1e-9) + 1


def traffic_events(problem: Problem) -> tuple[TrafficEvent, ...]:
    """Group the traffic's vehicles into events: a vehicle's window runs from the sample at or
    before ``entry_time - approach`` to the first sample at or after its rear axle leaves x = L;
    windows that overlap are one event (see the module docstring)."""
    _check_traffic(problem)
    fs = problem.measurement.sampling_rate
    span = problem.bridge.span
    approach = problem.traffic_record.approach
    windows = []
    for j, p in enumerate(problem.passages):
        s = math.floor((p.entry_time - approach) * fs + 1e-9)
        e = math.ceil((p.entry_time + p.crossing_duration(span)) * fs - 1e-9)
        windows.append((max(s, 0), e, j))
    windows.sort()
    events, current = [], None
    for s, e, j in windows:
        if current is not None and s < current[1]:
            current = (current[0], max(current[1], e), current[2] + [j])
        else:
            if current is not None:
                events.append(current)
            current = (s, e, [j])
    events.append(current)
    return tuple(TrafficEvent(k + 1, tuple(sorted(js)), s, e) for k, (s, e, js) in enumerate(events))


def traffic_vehicles(problem: Problem, events=None) -> tuple[TrafficVehicle, ...]:
    """The truth table of the traffic's vehicles (static axle loads from the vehicle models)."""
    events = traffic_events(problem) if events is None else events
    event_of = {j: ev.index for ev in events for j in ev.passages}
    return tuple(TrafficVehicle(vehicle=j + 1, entry_time=p.entry_time, speed=p.speed,
                                axle_weights=tuple(float(x) for x in p.static_axle_loads),
                                spacings=tuple(round(float(x), 9) for x in np.diff(p.axle_offsets)),
                                event=event_of[j])
                 for j, p in enumerate(problem.passages))


def _check_traffic(problem: Problem) -> None:
    if problem.traffic_record is None:
        raise ValueError("traffic: the problem has no [traffic] table")


# --------------------------------------------------------------------------- simulation
class _FreeBridge:
    """The bridge's modes with no axle on the span: the crossing's Newmark recursion, one sample
    (``substeps`` steps) at a time, uncoupled mode by mode."""

    def __init__(self, problem: Problem, beam, time_step: float, substeps: int):
        from bwim.model.interaction import NEWMARK_GAMMA, newmark_coefficients

        ei, rho_a = problem.bridge.flexural_rigidity, problem.bridge.mass_per_length
        lam = beam.unit_eigenvalues
        k = ei / rho_a * lam                                        # omega^2 (mass-normalised)
        c = math.sqrt(ei / rho_a) * 2 * beam.modal_damping_ratios * np.sqrt(lam)
        a0, a1, a2, a3, a4, a5 = newmark_coefficients(time_step)
        h, g = time_step, NEWMARK_GAMMA
        n_b = lam.size
        one = np.zeros((n_b, 3, 3))                                 # state [q, q', q'']
        for col in range(3):
            u, ud, ua = (np.eye(3)[col][:, None] * np.ones(n_b)).reshape(3, n_b)
            u_new = (a0 * u + a2 * ud + a3 * ua + c * (a1 * u + a4 * ud + a5 * ua)) / (k + a1 * c + a0)
            ua_new = a0 * (u_new - u) - a2 * ud - a3 * ua
            ud_new = ud + h * ((1 - g) * ua + g * ua_new)
            one[:, :, col] = np.stack([u_new, ud_new, ua_new], axis=1)
        self.sample_map = np.linalg.matrix_power(one, substeps)    # (n_b, 3, 3)
        self.moment_rows = _moment_rows(problem, beam)

    def run(self, state: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``n`` samples on from ``state`` (n_b, 3): the moments (n, k) and the last state."""
        q = np.empty((n, state.shape[0]))
        for i in range(n):
            state = np.einsum("mij,mj->mi", self.sample_map, state)
            q[i] = state[:, 0]
        return q @ self.moment_rows.T, state


def _event_run(problem: Problem, event: TrafficEvent, road, bridge_state, beam):
    """Simulate one event from the carried modal bridge state (n_b, 3); returns the moments at
    its samples (n, k), the axle forces at its samples (n, n_axles) and the last bridge state."""
    from bwim.model.interaction import (CHUNK_STEPS, CompositeVehicle, CrossingGrid, axle_speeds,
                                        crossing_graph, crossing_grid, run_in_chunks, time_grid)
    from bwim.sizes import check_simulation

    sub = replace(problem, passages=tuple(problem.passages[j] for j in event.passages),
                  traffic_record=None)
    base = time_grid(sub)
    fs = problem.measurement.sampling_rate
    n_samples = event.end_sample - event.start_sample
    grid = CrossingGrid(base.time_step, n_samples * base.substeps, base.substeps, event.start_sample / fs)
    check_simulation(sub, grid.time_step, grid.n_steps)
    crossing_grid(sub, beam)                         # the step resolves these vehicles' modes
    graph = crossing_graph(sub, grid)
    xs = sub.axle_positions(grid.times)
    v = axle_speeds(sub)
    W = np.vstack([road.elevation(xs).T, (v[None, :] * road.slope(xs)).T])
    X = xs.T.copy()
    p = np.concatenate([[problem.bridge.flexural_rigidity, problem.bridge.mass_per_length],
                        CompositeVehicle([q.vehicle for q in sub.passages]).parameter_values])
    consts = graph.constants(p)
    cmat = np.tile(np.asarray(consts), (1, CHUNK_STEPS))
    state0, p0, m0 = (np.asarray(o) for o in graph.initial(consts, X[:, 0], W[:, 0], v))
    n, n_b = graph.n, graph.n_b
    state0 = state0.copy()
    # the bridge as the previous event left it (the axles are on the approach: no load on it)
    state0[:n_b, 0] = bridge_state[:, 0]
    state0[n:n + n_b, 0] = bridge_state[:, 1]
    state0[2 * n:2 * n + n_b, 0] += bridge_state[:, 2]
    m0 = m0 + (_moment_rows(problem, beam) @ bridge_state[:, 0])[:, None]

    def chunk(s, Xc, Wc):
        return tuple(np.asarray(out) for out in graph.chunk(s, Xc, Wc, cmat, v))

    states, forces, moments = run_in_chunks(chunk, (state0, p0, m0), X, W, CHUNK_STEPS)
    idx = np.arange(0, grid.n_steps + 1, grid.substeps)
    last = states[:, -1]
    end_state = np.stack([last[:n_b], last[n:n + n_b], last[2 * n:2 * n + n_b]], axis=1)
    return moments[:, idx].T, forces[:, idx].T, end_state


def _moment_rows(problem, beam):
    """M = EI / sqrt(rhoA) Q_unit Phi_unit q (Eq. 3.54): the moments of the modal state with no
    load on the span (no local term)."""
    ei, rho_a = problem.bridge.flexural_rigidity, problem.bridge.mass_per_length
    return (ei / math.sqrt(rho_a)) * (beam.moment_rows_unit(problem.sensor_positions)
                                      @ beam.unit_mode_shapes)


def _record_road(problem: Problem, events):
    """One road for the whole record, over every stretch an axle visits in its event (so that
    every event sees the same realisation)."""
    from bwim.model.interaction import road_profile

    fs = problem.measurement.sampling_rate
    lo, hi = math.inf, -math.inf
    for ev in events:
        t = np.array([ev.start_sample / fs, ev.end_sample / fs])
        for j in ev.passages:
            x = problem.passages[j].axle_positions(t)
            lo, hi = min(lo, float(x.min())), max(hi, float(x.max()))
    return road_profile(problem, lo, hi)


def traffic_segments(problem: Problem, progress=None):
    """The noise-free record in order, one piece at a time (bounded memory).

    Yields ``(first_sample, moments, event)``: ``moments`` (n, k) [N m] at the samples
    ``first_sample ..`` (t = n / fs); ``event`` the :class:`TrafficEvent` and, for an event
    piece, also the axle forces: ``(event, forces)`` with forces (n, n_axles of the event) [N];
    None for free vibration.  The pieces cover samples 0 .. :func:`n_record_samples` - 1 once.
    ``progress(done, total)`` after each event.
    """
    from bwim.model.bridge import beam_for
    from bwim.model.interaction import time_grid

    events = traffic_events(problem)
    n_total = n_record_samples(problem)
    beam = beam_for(problem.bridge)
    base = time_grid(replace(problem, passages=problem.passages[:1], traffic_record=None))
    free = _FreeBridge(problem, beam, base.time_step, base.substeps)
    road = _record_road(problem, events)
    k = len(problem.sensor_positions)
    state = np.zeros((beam.unit_eigenvalues.size, 3))     # modal [q, q', q''] at sample pos - 1
    at_rest = True
    pos = 0                                               # next sample to yield
    for ev in list(events) + [None]:
        stop = n_total if ev is None else ev.start_sample  # free vibration up to here (exclusive)
        while pos < stop:
            m = min(GAP_BLOCK, stop - pos)
            if at_rest:
                yield pos, np.zeros((m, k)), None
            else:
                moments, state = free.run(state, m)
                yield pos, moments, None
            pos += m
        if ev is None:
            break
        skip = pos - ev.start_sample                      # 1: it starts where the last one ended
        if skip == 0 and not at_rest:
            _, state = free.run(state, 1)                 # the state at the event's first sample
        moments, forces, state = _event_run(problem, ev, road, state, beam)
        at_rest = False
        yield ev.start_sample + skip, moments[skip:], (ev, forces[skip:])
        pos = ev.end_sample + 1
        if progress is not None:
            progress(ev.index, len(events))


# --------------------------------------------------------------------------- records
IN_MEMORY_AXLE_CELLS = 10_000_000
"""Above this many (samples x axles) :func:`simulate_traffic` leaves out the axle histories."""


def simulate_traffic(problem: Problem, progress=None):
    """The traffic record in memory: a :class:`~bwim.record.Record` of ``t = n / fs``, the
    noise-free and measured moments (noise over the whole record, see the module docstring),
    every axle's position and force (the contact force during its vehicle's event, the static
    load outside it, where it is not simulated; left out, None, for records above
    :data:`IN_MEMORY_AXLE_CELLS`), the static axle loads, and ``info["vehicles"]`` (the
    :class:`TrafficVehicle` table) and ``info["events"]``.  For long records use
    :func:`write_traffic_record`, which streams to disk."""
    from bwim.model.measurement import add_noise
    from bwim.record import Record

    _check_traffic(problem)
    t0 = time.perf_counter()
    fs = problem.measurement.sampling_rate
    n = n_record_samples(problem)
    t = np.arange(n) / fs
    moments = np.empty((n, len(problem.sensor_positions)))
    with_axles = n * problem.n_axles <= IN_MEMORY_AXLE_CELLS
    forces = np.tile(problem.static_axle_loads, (n, 1)) if with_axles else None
    first_axle = np.cumsum([0] + [p.n_axles for p in problem.passages])
    events = traffic_events(problem)
    for first, m, ev in traffic_segments(problem, progress):
        moments[first:first + len(m)] = m
        if ev is not None and with_axles:
            event, f = ev
            cols = np.concatenate([np.arange(first_axle[j], first_axle[j + 1]) for j in event.passages])
            forces[first:first + len(f)][:, cols] = f
    meas = problem.measurement
    measured = add_noise(moments, meas.noise_level, meas.noise_seed)
    return Record(t=t, measured_moments=measured,
                  sensor_positions=np.asarray(problem.sensor_positions), moments=moments,
                  axle_positions=problem.axle_positions(t) if with_axles else None,
                  axle_forces=forces, static_axle_loads=problem.static_axle_loads,
                  info={"vehicles": traffic_vehicles(problem, events), "events": events,
                        "noise_std_basis_Nm": moments.std(axis=0),
                        "run_time": time.perf_counter() - t0})


def _write_rows(fh, columns: np.ndarray) -> None:
    np.savetxt(fh, columns, delimiter=",", fmt="%.17g")


def write_traffic_record(problem: Problem, out_dir, truth: bool = True, progress=None,
                         chunk_rows: int = 20000, file=None) -> dict:
    """Simulate the traffic record and write it to ``out_dir`` in bounded memory.

    Files: ``measurements.csv`` (t, M_1..M_k), with ``truth`` also ``truth.csv`` (t, the
    noise-free M_1..M_k), and ``vehicles.csv`` (:func:`write_vehicles`).  Two passes: the
    events, one at a time, write the noise-free moments to a temporary binary file beside the
    outputs (unnamed: removed even if the run is killed) while the per-gauge mean and variance accumulate (Chan's pairwise update); then the
    noise (``Ep std(Z) N(0,1)``, std over the whole record) is added ``chunk_rows`` rows at a
    time and the CSV files are written.  Memory: one event's crossing and a chunk.  ``file``
    maps an output name to its path (default ``out_dir / name``; :class:`bwim.outputs.OutputFolder`'s
    ``file``).  Returns a summary dict (counts, peaks, the std used, timings).
    """
    from bwim.io import replacing

    _check_traffic(problem)
    out_dir = Path(out_dir)
    path_of = file or (lambda name: out_dir / name)
    t_start = time.perf_counter()
    fs = problem.measurement.sampling_rate
    k = len(problem.sensor_positions)
    n_total = n_record_samples(problem)
    events = traffic_events(problem)
    count, mean, m2 = 0, np.zeros(k), np.zeros(k)
    peak = np.full(k, -np.inf)
    force_min, force_max = np.inf, -np.inf
    # an unnamed temporary file beside the outputs: gone when closed, even if the run is killed
    with tempfile.TemporaryFile(dir=out_dir) as raw:
        for first, m, ev in traffic_segments(problem, progress):
            m = np.ascontiguousarray(m, dtype=float)
            m.tofile(raw)
            nb = len(m)
            if nb:
                bm = m.mean(axis=0)
                bm2 = ((m - bm) ** 2).sum(axis=0)
                delta = bm - mean
                tot = count + nb
                mean = mean + delta * nb / tot
                m2 = m2 + bm2 + delta ** 2 * count * nb / tot
                count = tot
                peak = np.maximum(peak, m.max(axis=0))
            if ev is not None and ev[1].size:
                force_min = min(force_min, float(ev[1].min()))
                force_max = max(force_max, float(ev[1].max()))
        sim_time = time.perf_counter() - t_start
        std = np.sqrt(m2 / count)
        meas = problem.measurement
        rng = np.random.default_rng(meas.noise_seed)
        header = ",".join(["t"] + [f"M_{j + 1}" for j in range(k)])
        names = ["measurements.csv"] + (["truth.csv"] if truth else [])
        with ExitStack() as stack:
            handles = []
            for name in names:
                tmp = stack.enter_context(replacing(path_of(name)))
                handles.append(stack.enter_context(open(tmp, "w", encoding="utf-8")))
                handles[-1].write(header + "\n")
            raw.flush()
            z_all = np.memmap(raw, dtype=float, mode="r", shape=(n_total, k))
            for a in range(0, n_total, chunk_rows):
                b = min(n_total, a + chunk_rows)
                z = np.array(z_all[a:b])
                t = (np.arange(a, b) / fs)[:, None]
                noisy = z
                if meas.noise_level:
                    noisy = z + meas.noise_level * std[None, :] * rng.standard_normal(z.shape)
                _write_rows(handles[0], np.hstack([t, noisy]))
                if truth:
                    _write_rows(handles[1], np.hstack([t, z]))
            del z_all
            for handle in handles:
                handle.close()                # before the renames of the ExitStack
    vehicles = traffic_vehicles(problem, events)
    write_vehicles(path_of("vehicles.csv"), vehicles)
    return {
        "duration_s": problem.traffic_record.duration,
        "samples": n_total,
        "sampling_rate_Hz": fs,
        "vehicles": len(vehicles),
        "events": len(events),
        "events_with_several_vehicles": sum(len(e.passages) > 1 for e in events),
        "sensor_positions_m": list(problem.sensor_positions),
        "peak_moments_Nm": peak.tolist(),
        "noise_level": problem.measurement.noise_level,
        "noise_std_basis_Nm": std.tolist(),
        "noise_std_basis": "std of each gauge's noise-free moments over the whole record",
        "axle_force_min_N": force_min,
        "axle_force_max_N": force_max,
        "negative_axle_force": bool(force_min < 0),
        "simulate_time_s": sim_time,
        "run_time_s": time.perf_counter() - t_start,
        "files": names + ["vehicles.csv"],
    }
