"""Events: the intervals of a record in which something is on the bridge.

A bridge WIM record is hours of strain with vehicles in it.  :func:`find_events` finds them in
a record of any length, read in chunks (a measurements file through
:func:`bwim.io.iter_measurements`, never loaded whole), in two passes:

1. **Baseline and noise** over fixed blocks of ``block`` seconds of samples (independent of the
   reading chunks).  In each block and gauge: a drift slope, the mode of the slopes between
   samples half a block apart and of the outer quarters' end pairs, and a level at the block's centre, the mode of the samples with
   that slope removed; both again from the quiet samples (within 3 noise sigma of that line)
   only (:func:`_block_line`); then each block takes the median of its 2K+1 neighbours' slopes and
   of their levels carried to its centre along that slope (robust to blocks full of traffic;
   at the ends the 2K+1 blocks are the first or last ones).
   The baseline is the straight lines through those centre values (extended at the ends along
   the end slopes).  Every step is a median of quantities that shift by ``c + d t`` when
   ``c + d t`` is added to the record, so an offset and a linear drift change the baseline by
   exactly that and the events not at all.  The white-noise level of each gauge is
   :func:`bwim.trust.noise_sigma` (1.4826 MAD of the second differences / sqrt 6, blind to
   offset, drift and the slow vehicle signal) per block, then the median over blocks.
2. **Detection.** The baseline-removed moments are smoothed by a centred moving average of
   ``smoothing`` seconds (m samples: the noise's sigma falls to sigma / sqrt(m), the bridge's
   free vibration to a few per cent); the statistic is the largest ``|smoothed| / sigma_j``
   over the gauges, in units of the raw noise sigma, so that neither the noise nor a baseline
   error of a fraction of sigma reaches the thresholds.  Hysteresis: an event is a run of
   samples with statistic >= ``off`` that reaches ``on`` somewhere; runs shorter than
   ``min_duration`` are dropped, the others padded by ``padding`` on both sides and merged when
   they overlap or are less than ``merge_gap`` apart (two vehicles on the bridge at once, or one
   right behind the other, are one event).

Every computation is defined on the record's samples (fixed blocks, explicit sums in a fixed
order), so a record read in chunks of any size gives exactly the events of the whole record.
Units: times [s], moments [N m]; the record needs a uniform sample interval (a gap or a change of
step is refused, naming the time).
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
from pathlib import Path

import numpy as np

from bwim.validation import check_nonnegative, check_positive, shown

STEP_TOLERANCE = 1e-6
"""Relative deviation of a sample interval from the record's that counts as a gap or a change
of step."""


@dataclass(frozen=True)
class EventSettings:
    """The detection's parameters (see the module docstring).

    block : baseline block length [s]; longer than an event.
    neighbours : K, blocks each side whose slopes and levels the baseline's median takes.
    smoothing : moving-average length [s] of the detection statistic: long against the
        bridge's periods (a 0.5 s mean passes 5 % of a 5.7 Hz free vibration) and short against
        a crossing.
    on, off : hysteresis thresholds of the smoothed moment in multiples of the (raw) noise
        sigma (on > off); with the default smoothing at 200 Hz the smoothed noise's sigma is
        sigma / 10, so ``on`` is 20 of its sigmas.
    padding : added before and after each event [s].
    min_duration : shortest run kept [s] (before padding).
    merge_gap : events closer than this after padding are merged [s].  With the defaults,
        vehicles whose times on the bridge are less than about 2 padding + smoothing = 1.5 s
        apart are one event.
    relative_floor : the noise sigma used is at least this fraction of the largest
        baseline-removed moment (a noise-free record would otherwise have sigma ~ 0).
    """

    block: float = 20.0
    neighbours: int = 2
    smoothing: float = 0.5
    on: float = 2.0
    off: float = 1.0
    padding: float = 0.5
    min_duration: float = 0.1
    merge_gap: float = 0.0
    relative_floor: float = 1e-4

    def __post_init__(self):
        for name in ("block", "smoothing", "on", "off"):
            check_positive(f"events.{name}", getattr(self, name))
        for name in ("padding", "min_duration", "merge_gap", "relative_floor"):
            check_nonnegative(f"events.{name}", getattr(self, name))
        if int(self.neighbours) != self.neighbours or self.neighbours < 0:
            raise ValueError(f"events.neighbours must be a non-negative integer, got {shown(self.neighbours)}")
        if not self.on > self.off:
            raise ValueError(f"events.on = {self.on!r} must exceed events.off = {self.off!r}")


@dataclass(frozen=True)
class Event:
    """One interval with something on the bridge.

    index : 1 first.
    start, end : first and last time of the interval [s] (padding included).
    start_sample, end_sample : their sample indices in the record (end inclusive).
    peak : largest baseline-removed moment at each gauge inside the interval [N m].
    peak_time : time of the largest detection statistic [s].
    sensors : the gauges (0-based, the order of M_1..M_k) whose smoothed moment reached ``on``.
    """

    index: int
    start: float
    end: float
    start_sample: int
    end_sample: int
    peak: tuple[float, ...]
    peak_time: float
    sensors: tuple[int, ...]

    @property
    def duration(self) -> float:
        """end - start [s]."""
        return self.end - self.start


@dataclass(frozen=True)
class Detection:
    """What :func:`find_events` found: the events and what they were found against.

    events : the :class:`Event` s, in time order (also ``len``, iteration and indexing).
    noise_sigma : white-noise level of each gauge [N m] (the raw samples').
    thresholds : the ``on`` level of each gauge's smoothed moment [N m].
    sampling_rate : [Hz]; t0 : first time [s]; n_samples : samples of the record.
    baseline_times, baseline_values, baseline_slopes : the baseline's centre times [s],
        values (n_blocks, k) [N m] and end slopes (2, k) [N m / s] (:meth:`baseline`).
    settings : the :class:`EventSettings` used.
    """

    events: tuple[Event, ...]
    noise_sigma: tuple[float, ...]
    thresholds: tuple[float, ...]
    sampling_rate: float
    t0: float
    n_samples: int
    baseline_times: np.ndarray = field(repr=False)
    baseline_values: np.ndarray = field(repr=False)
    baseline_slopes: np.ndarray = field(repr=False)
    settings: EventSettings = EventSettings()

    def __len__(self) -> int:
        return len(self.events)

    def __iter__(self):
        return iter(self.events)

    def __getitem__(self, i) -> Event:
        return self.events[i]

    def baseline(self, t) -> np.ndarray:
        """The baseline (offset and drift) at times ``t`` [s], shape (len(t), k) [N m]."""
        return _baseline(np.asarray(t, dtype=float), self.baseline_times, self.baseline_values,
                         self.baseline_slopes)


# --------------------------------------------------------------------------- sources
def _source(source, chunk_rows: int):
    """A function returning a fresh iterator of (t, moments) chunks of ``source``."""
    from bwim.record import Record

    if isinstance(source, Record):
        t, z = np.asarray(source.t, dtype=float), np.asarray(source.measured_moments, dtype=float)

        def chunks():
            for a in range(0, t.size, chunk_rows):
                yield t[a:a + chunk_rows], z[a:a + chunk_rows]
        return chunks
    if isinstance(source, (str, Path)):
        from bwim.io import iter_measurements

        return lambda: iter_measurements(source, chunk_rows)
    raise ValueError(f"find_events: the record must be a Record or the path of a measurements "
                     f"file, got {type(source).__name__}")


def _blocks(chunks, size: int):
    """Fixed blocks of ``size`` samples (the last between size/2 and 1.5 size, or the whole
    record if shorter), whatever the chunks: (t, z) pairs."""
    bt, bz, n = [], [], 0
    for t, z in chunks:
        bt.append(t)
        bz.append(z)
        n += t.size
        if n >= 2 * size:
            t_all, z_all = np.concatenate(bt), np.concatenate(bz)
            cut = (n // size - 1) * size                # keep >= size samples for the end rule
            for a in range(0, cut, size):
                yield t_all[a:a + size], z_all[a:a + size]
            bt, bz, n = [t_all[cut:]], [z_all[cut:]], n - cut
    if n:
        t_all, z_all = np.concatenate(bt), np.concatenate(bz)
        if n >= size + size // 2:
            yield t_all[:size], z_all[:size]
            yield t_all[size:], z_all[size:]
        else:
            yield t_all, z_all


# --------------------------------------------------------------------------- pass 1
QUIET = 3.0
"""Samples within this many noise sigmas of a block's line are quiet: the line's next
iteration is their median."""


def _densest(values: np.ndarray, width: float) -> float:
    """The median of the most populated window of ``width`` among ``values`` (a mode: quiet
    samples crowd around the baseline, a vehicle's spread over its whole range)."""
    v = np.sort(values)
    counts = np.searchsorted(v, v + width, side="right") - np.arange(v.size)
    i = int(np.argmax(counts))
    return float(np.median(v[i:i + counts[i]]))


def _block_line(t: np.ndarray, z: np.ndarray, sigma: np.ndarray, iterations: int = 3):
    """Centre time, slope (k,) and level (k,) of one block.

    The slope is first the mode (:func:`_densest`) of the slopes between samples half a block
    apart, the level the mode (window 2 sigma) of the samples less the slope, then both again
    over the quiet samples only (within :data:`QUIET` sigma of the line; the median of their
    slopes and of them): a block busy with traffic does not lift it.  Each step shifts by
    exactly d and c + d t_c when c + d t is added to the record."""
    n, k = z.shape
    tc = float(np.median(t))
    h = n // 2
    slope, level = np.zeros(k), np.zeros(k)
    # pairs (a, b): half a block apart, and the end pairs (i, n-1-i) of the outer quarters, which
    # are both quiet when one vehicle fills the middle half of a block (a short record's only
    # block: no lag-h pair is quiet then)
    q = n // 4
    a = np.concatenate([np.arange(h), np.arange(q)]).astype(int)
    b = np.concatenate([np.arange(h) + h, n - 1 - np.arange(q)]).astype(int)
    dt_pairs = (t[b] - t[a]) if h >= 1 else None
    for j in range(k):
        if h >= 1:          # quiet pairs' slopes crowd within sqrt(2) sigma / dt of the drift
            slope[j] = _densest((z[b, j] - z[a, j]) / dt_pairs,
                                2.0 * math.sqrt(2.0) * sigma[j] / float(t[2 * h - 1] - t[h - 1]))
        level[j] = _densest(z[:, j] - slope[j] * (t - tc), 2.0 * sigma[j])
    for _ in range(iterations):
        r = z - level[None, :] - slope[None, :] * (t - tc)[:, None]
        quiet = np.abs(r) <= QUIET * sigma[None, :]
        for j in range(k):
            if h >= 1:
                ok = quiet[a, j] & quiet[b, j]
                if ok.any():
                    slope[j] = np.median((z[b, j] - z[a, j])[ok] / dt_pairs[ok])
            q = quiet[:, j] if quiet[:, j].any() else np.ones(n, dtype=bool)
            level[j] = np.median(z[q, j] - slope[j] * (t[q] - tc))
    return tc, slope, level


def _baseline(t, times, values, slopes):
    out = np.empty((t.size, values.shape[1]))
    for j in range(values.shape[1]):
        out[:, j] = np.interp(t, times, values[:, j])
        lo, hi = t < times[0], t > times[-1]
        out[lo, j] = values[0, j] + slopes[0, j] * (t[lo] - times[0])
        out[hi, j] = values[-1, j] + slopes[1, j] * (t[hi] - times[-1])
    return out


def _check_steps(t, prev, dt):
    """The sample interval is uniform (within :data:`STEP_TOLERANCE`)."""
    steps = np.diff(t if prev is None else np.concatenate([[prev], t]))
    bad = np.abs(steps - dt) > STEP_TOLERANCE * dt
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        before = (t[i] if prev is None else (prev if i == 0 else t[i - 1]))
        raise ValueError(f"events: the record's sample interval changes at t = {float(before):.6g} s "
                         f"(a step of {float(steps[i]):.6g} s, the record's is {dt:.6g} s): a gap or a "
                         f"non-uniform step; split the record there")


# --------------------------------------------------------------------------- the search
def find_events(record, settings: EventSettings | None = None, chunk_rows: int = 50_000,
                **options) -> Detection:
    """Find the intervals in which something is on the bridge (see the module docstring).

    Parameters
    ----------
    record : a :class:`~bwim.record.Record` (its measured moments) or the path of a
        measurements file (``t, M_1..M_k``), read ``chunk_rows`` rows at a time.
    settings : :class:`EventSettings`; ``options`` are its fields in place of their values.
    chunk_rows : rows read at a time; the result does not depend on it.

    Returns
    -------
    Detection
        The events (start, end [s], peak [N m], sensors, ...), the noise level and thresholds
        of each gauge, and the baseline.
    """
    from dataclasses import replace

    from bwim.trust import noise_sigma

    settings = replace(settings or EventSettings(), **options)
    if int(chunk_rows) != chunk_rows or chunk_rows < 1:
        raise ValueError(f"find_events: chunk_rows must be a positive integer, got {shown(chunk_rows)}")
    chunks = _source(record, int(chunk_rows))

    # ---- the sample interval from the first two samples, the record's extent
    t0 = dt = None
    n = 0
    prev = None
    for t, z in chunks():
        if t.size == 0:
            continue
        if t0 is None:
            t0 = float(t[0])
        if dt is None:
            both = t[:2] if t.size >= 2 else (np.array([prev, t[0]]) if prev is not None else None)
            if both is not None:
                dt = float(both[1] - both[0])
        if dt is not None:
            _check_steps(t, prev, dt)
        prev = float(t[-1])
        n += t.size
        k = z.shape[1]
    if n < 3:
        raise ValueError(f"events: the record needs at least 3 samples, got {n}")
    dt = (prev - t0) / (n - 1)                         # the mean step: times of the samples
    fs = 1.0 / dt

    # ---- pass 1: blocks
    size = max(3, round(settings.block * fs))
    times, slopes, levels, sigmas, devs = [], [], [], [], []
    for bt, bz in _blocks(chunks(), size):
        sg = noise_sigma(bz)
        tc, s, lv = _block_line(bt, bz, sg)
        times.append(tc)
        slopes.append(s)
        levels.append(lv)
        sigmas.append(sg)
        devs.append(np.max(np.abs(bz - lv[None, :] - s[None, :] * (bt - tc)[:, None]), axis=0))
    times, slopes, levels = np.array(times), np.array(slopes), np.array(levels)
    nb, K = times.size, settings.neighbours
    values, smooth_slopes = np.empty_like(levels), np.empty_like(slopes)
    for b in range(nb):
        lo = min(max(0, b - K), max(0, nb - 1 - 2 * K))   # 2K+1 blocks, shifted at the ends
        nbr = slice(lo, min(nb, lo + 2 * K + 1))
        s_b = np.median(slopes[nbr], axis=0)
        smooth_slopes[b] = s_b
        values[b] = np.median(levels[nbr] + s_b[None, :] * (times[b] - times[nbr])[:, None], axis=0)
    end_slopes = np.vstack([smooth_slopes[0], smooth_slopes[-1]])
    sigma = np.median(np.array(sigmas), axis=0)
    sigma = np.maximum(sigma, settings.relative_floor * np.max(np.array(devs), axis=0))
    sigma = np.where(sigma > 0, sigma, np.finfo(float).tiny)

    # ---- pass 2: the statistic and its runs
    m = max(1, round(settings.smoothing * fs))
    m += (m + 1) % 2                                   # odd: centred
    h = m // 2
    scale = sigma                                      # thresholds in raw noise sigmas
    runs = []                                          # (start, end, peak, stat, stat_at, sensors)
    open_run = None
    buf = None                                         # raw residual rows not yet smoothed (+2h)
    gx0 = -h                                           # sample index of buf[0]

    def process(x, gx0, final=False):
        nonlocal open_run
        n_out = x.shape[0] - 2 * h
        if n_out <= 0:
            return
        acc = x[0:n_out].copy()
        for i in range(1, m):                          # explicit order: chunk-independent sums
            acc += x[i:i + n_out]
        smooth = acc / m
        raw = x[h:h + n_out]
        ratio = np.abs(smooth) / scale[None, :]
        stat = ratio.max(axis=1)
        above_off = stat >= settings.off
        above_on = stat > settings.on
        first = gx0 + h                                # sample index of smooth[0]
        d = np.diff(np.concatenate([[0], above_off.astype(np.int8), [0]]))
        starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
        if open_run is not None and (starts.size == 0 or starts[0] != 0):
            runs.append(open_run)
            open_run = None
        for a, b in zip(starts, stops):
            seg = slice(a, b)
            i_max = a + int(np.argmax(stat[seg]))
            info = [first + a, first + b - 1, raw[seg].max(axis=0), float(stat[i_max]),
                    first + i_max, (ratio[seg] > settings.on).any(axis=0), bool(above_on[seg].any())]
            if a == 0 and open_run is not None:
                o = open_run
                o[1] = info[1]
                o[2] = np.maximum(o[2], info[2])
                if info[3] > o[3]:
                    o[3], o[4] = info[3], info[4]
                o[5] = o[5] | info[5]
                o[6] = o[6] or info[6]
            else:
                if open_run is not None:
                    runs.append(open_run)
                open_run = info
            if b < n_out:
                runs.append(open_run)
                open_run = None

    for t, z in chunks():
        if t.size == 0:
            continue
        r = z - _baseline(t, times, values, end_slopes)
        if buf is None:
            buf = np.vstack([np.zeros((h, r.shape[1])), r])       # zeros before the record
        else:
            buf = np.vstack([buf, r])
        n_out = buf.shape[0] - 2 * h
        if n_out > 0:
            process(buf, gx0)
            buf = buf[n_out:]
            gx0 += n_out
    buf = np.vstack([buf, np.zeros((h, buf.shape[1]))])             # and after it
    process(buf, gx0)
    if open_run is not None:
        runs.append(open_run)

    # ---- keep, pad, merge
    min_len = settings.min_duration * fs
    pad = round(settings.padding * fs)
    gap = round(settings.merge_gap * fs)
    kept = [r for r in runs if r[6] and (r[1] - r[0] + 1) >= min_len]
    merged = []
    for r in kept:
        s, e = max(0, r[0] - pad), min(n - 1, r[1] + pad)
        if merged and s <= merged[-1][1] + gap + 1:          # overlapping, touching or close
            o = merged[-1]
            o[1] = max(o[1], e)
            o[2] = np.maximum(o[2], r[2])
            if r[3] > o[3]:
                o[3], o[4] = r[3], r[4]
            o[5] = o[5] | r[5]
        else:
            merged.append([s, e, r[2].copy(), r[3], r[4], r[5].copy()])
    events = tuple(Event(index=i + 1, start=float(t0 + s * dt), end=float(t0 + e * dt),
                         start_sample=int(s), end_sample=int(e), peak=tuple(float(x) for x in pk),
                         peak_time=float(t0 + at * dt), sensors=tuple(int(j) for j in np.flatnonzero(on)))
                   for i, (s, e, pk, _, at, on) in enumerate(merged))
    return Detection(events=events, noise_sigma=tuple(float(x) for x in sigma),
                     thresholds=tuple(float(x) for x in settings.on * scale),
                     sampling_rate=float(fs), t0=float(t0), n_samples=int(n), baseline_times=times,
                     baseline_values=values, baseline_slopes=end_slopes, settings=settings)


def event_records(record, detection: Detection, chunk_rows: int = 50_000,
                  remove_baseline: bool = True, sensor_positions=None):
    """The samples of each event, one pass over the record: yields ``(event, Record)``.

    Each :class:`~bwim.record.Record` holds the event's samples (``start_sample`` ..
    ``end_sample``) with, by default, the detection's baseline removed from the moments [N m];
    ``sensor_positions`` [m] if given (a file does not say where its gauges are), else NaN.
    ``record`` is what :func:`find_events` read (a Record or a measurements file); memory: one
    chunk and one event.
    """
    from bwim.record import Record

    chunks = _source(record, int(chunk_rows))
    events = list(detection.events)
    pending, pos = 0, 0
    parts_t, parts_z = [], []
    for t, z in chunks():
        n = t.size
        while pending < len(events):
            ev = events[pending]
            a, b = max(ev.start_sample, pos), min(ev.end_sample + 1, pos + n)
            if a < b:
                parts_t.append(t[a - pos:b - pos])
                parts_z.append(z[a - pos:b - pos])
            if ev.end_sample + 1 > pos + n:
                break                                      # the event goes on in the next chunk
            tt, zz = np.concatenate(parts_t), np.vstack(parts_z)
            if remove_baseline:
                zz = zz - detection.baseline(tt)
            k = zz.shape[1]
            sensors = (np.full(k, np.nan) if sensor_positions is None
                       else np.asarray(sensor_positions, dtype=float))
            yield ev, Record(t=tt, measured_moments=zz, sensor_positions=sensors,
                             info={"event": ev.index})
            parts_t, parts_z = [], []
            pending += 1
        pos += n
        if pending == len(events):
            return
