"""Result flags: what the record says about an estimate that the solver's status does not.

A solver reports ``Solve_Succeeded`` for the best fit it can find, whether or not the fit means
anything: sign-flipped moments give 0 kN at the lower bound, moments in kN m give 0.1 kN axles, a
record of another vehicle gives weights at a bound or negative, a noise-only record gives 0 kN.
:func:`result_warnings` checks an :class:`~bwim.estimate.Estimate` against the problem and the
record it came from and returns the warnings (:class:`ResultWarning`: a short code and a message
with the numbers); :func:`bwim.identify` stores them in ``Estimate.warnings`` (summary.json's
``warnings``; ``bwim identify`` prints ``flagged: ...`` and ``--strict`` exits 3).

Every threshold is a named constant below with the measurement it rests on.  "Clean" means the
bundled problems (``problems/*.toml``) and the reference problem at 200 Hz with 0-20 % noise;
"faults" the sign-flipped record, moments in kN m, the signal delayed by 0.5 s, a noise-only and
an all-zero record, the five-axle record on the two-axle problem, a 3 Hz record.  None of the
clean cases is flagged.

The noise of a record is estimated per sensor from the second difference of the moments, which
removes a smooth signal: ``sigma_j = 1.4826 MAD(d2 Z_j) / sqrt(6)`` (white noise of variance
sigma^2 gives a second difference of variance 6 sigma^2; the MAD is robust to the crossing's few
kinks).  A record sampled so coarsely that the signal's own curvature dominates the second
difference is flagged as sparse instead (the noise estimate is not used then).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# ====================================================================== thresholds
MAX_RELATIVE_RESIDUAL = 0.4
"""Largest relative residual ||Z - Z_fit|| / ||Z|| (over the record) of an unflagged estimate.
Measured, Method I: clean cases 0.011-0.155, 0.231 on ISO-C with 5 % noise (the bridge's vibration
the static model cannot fit), 0.114 at 20 % noise; faults 0.52 (five-axle record) to 1.0
(sign-flipped, noise only)."""

MAX_RELATIVE_RESIDUAL_METHOD_TWO = 0.2
"""The same for Method II (DP, DP+USC, MHE), whose time-varying loads follow the record closely.
Measured: clean cases 0.000-0.030, 0.053 at 10 % noise and 0.105 at 20 % noise; faults 0.26 (3 Hz
record), 0.34-0.36 (five-axle record, signal delayed 0.5 s), 0.98 (noise only), 1.0
(``lambda = 1e300``)."""

MIN_SIGNAL_TO_NOISE = 10.0
"""Smallest max|Z_j| / sigma_j of a sensor whose signal counts as distinguishable from noise.
Measured: clean cases 56-351 (5 % to 1 % noise), 15-20 at 20 % noise; a noise-only record 3-4."""

NOISE_FREE_SIGNAL_TO_NOISE = 500.0
"""max|Z_j| / sigma_j above which (every sensor) a record counts as (nearly) noise free.  Measured:
noise-free records 800-990 (100 Hz on an 8-element bridge, ``tests/test_estimate.py``: the noise
estimate then sees the signal's own curvature) to 2700 (reference, 200 Hz) and 69000 (1 kHz);
records with 1 % noise 274-351.  On a noise-free record GCV rightly wants the least
regularisation, so its choice of the grid's smallest lambda is not flagged there
(``problems/reference.toml``, DP: lambda = 1e-6, the grid's first point)."""

AXLE_WEIGHT_RANGE_N = (1.0e3, 250.0e3)
"""Plausible axle weights [N].  Below 1 kN no road vehicle's axle (a car's is ~5 kN; moments in
kN m give the reference truck's 110 kN axle as 0.1 kN); above 250 kN no legal or usual
overloaded axle (the five-axle record on the two-axle problem gives 254-410 kN).  Bundled
problems: 11.4 (a light axle of two trucks) to 110 kN."""

GROSS_WEIGHT_RANGE_N = (5.0e3, 1500.0e3)
"""Plausible gross weights of one vehicle [N] (a car ~10 kN; 1500 kN above any abnormal-load
permit of the bundled studies).  Bundled problems: 36.6 kN (two moving forces, DP) to 345.7 kN
(``static_5axle``)."""

MIN_SAMPLES_ON_SPAN = 10
"""Fewest samples an axle must be on the span for an estimate to count as determined by the
record.  Measured: bundled records 200-1500 an axle; a 3 Hz record of the reference crossing has
5 (7 samples in all), and gives DP+USC 299.7 and -99.4 kN ``converged``."""

NYQUIST_FACTOR = 2.0
"""Method II models the bridge's dynamics: a record sampled below NYQUIST_FACTOR times the lowest
natural frequency the model keeps resolves none of its modes.  (The model's highest modes lie far
above any record's Nyquist frequency, exactly discretised; the bundled problems keep modes up to
570 Hz at 200 Hz.)  Reference bridge: f_1 = 5.7 Hz, so at least 11.4 Hz."""

HOGGING_BALANCE = -0.5
"""sum(Z) / sum|Z| over the record below which the moments count as mostly negative (hogging), the
sign of gauges wired the wrong way round.  Measured: sagging records +0.994 to +0.999 (reference,
the bundled measured and five-axle records), the sign-flipped reference -0.999, noise only -0.07."""

ENTRY_TIME_RESIDUAL_RATIO = 0.8
"""A record that Method I's unconstrained fit explains with a residual below this fraction of the
given timing's once the whole crossing is moved in time (:func:`arrival_offset`) is flagged: the
record's clock or the problem's ``entry_time`` is off.  Measured (relative residual at the best
offset / at the given one): 110 clean records, the bundled problems at 200 Hz with 0-10 % noise and
seeds 1-3, 0.921 (two moving forces, whose loads vary; best offset +73 ms) to 1.00, 0.97 on ISO-C at
10 m/s; the reference at 200 Hz with 2 % noise delayed by 5, 10 and 20 samples 0.84, 0.68 and 0.56
(at 5 % noise 0.89, 0.76 and 0.63; at 20 % noise a 20-sample delay gives 0.90).  Flagged from 10
samples (50 ms, 1 m at 20 m/s) at up to 5 % noise.  Not flagged, the limit: a 5-sample delay (25 ms)
moves ~20 kN between the reference truck's axles (88.4 / 115.5 kN for 110.3 / 93.1; the gross
stays within 0.1 %); a 20-sample delay, flagged, moves ~85 kN."""

ENTRY_TIME_SEARCH_FRACTION = 0.5
"""The timing search covers +- this fraction of the time the event is on the bridge."""

GEOMETRY_SPEED_RANGE = 0.15
"""The speed search of :func:`geometry_offset` covers +- this fraction of the detected speed."""

GEOMETRY_ENTRY_FRACTION = 0.1
"""... and the entry time +- this fraction of the crossing time L / v."""

GEOMETRY_RESIDUAL_RATIO = 0.88
"""A vehicle of ``bwim weigh``'s default path (Method I on the detection's geometry) whose record
:func:`geometry_offset` explains with a weighted residual sum of squares below this fraction of
the detection's, once its speed and entry time are moved, is refitted at the moved geometry
(:func:`bwim.weighing.check_geometry`).  Measured on the one-hour benchmark record
(``scripts/benchmark_weigh.py``, 379 vehicles): the six vehicles with gross errors of 5.5-9.6 %
(the slow vehicle of an event where a faster one follows it, detected 7-10 % slow) 0.34-0.83;
every other vehicle 0.90 (gross -2.7 %) to 1.00, 99 % of them above 0.98."""

LIGHT_AXLE_FRACTION = 0.5
"""A vehicle's lightest axle below this fraction of its lighter neighbour's is tested as spurious
(:func:`bwim.weighing.check_geometry`: refitted without it, compared by BIC)."""

AXLE_HAC_BANDWIDTH = 2.0
""":func:`axle_t_values`' Bartlett bandwidth in correlation times of the residual."""

AXLE_DROP_T = 3.0
"""An axle of a vehicle of three or more axles whose t-value (:func:`axle_t_values`) is below this
is dropped by :func:`bwim.weighing.check_geometry`: its weight is not distinguishable from zero
at three standard errors of the residual as it is (measured on the one-hour benchmark record: 28
of the 42 two-axle trucks detected with 3-5 axles have such an axle, 15 of them are counted
right after the drops; on a mixed record, ``scripts/make_traffic_record.py --minutes 15 --mix 0.6
--seed 7``, none of the 27 right counts of its 50 three-axle and 3S2 trucks is lost)."""

AXLE_COUNT_T = 5.0
"""A vehicle of three or more axles left with an axle whose t-value is below this is flagged
``axle_count_uncertain`` (:data:`WEIGH_CODES`)."""

LIGHT_AXLE_T = 12.0
"""... and one with a light axle (:data:`LIGHT_AXLE_FRACTION` of its lighter neighbour's) whose
t-value is below this (measured on the one-hour record: six two-axle trucks at 22-30 m/s detected
with a light middle axle, 16-28 kN between two of 38-99 kN, t 3.8-10.0, five of them above
:data:`AXLE_COUNT_T`; 12 leaves a margin above the largest.  The light front axles of 3S2 trucks,
t 4-9, are flagged too)."""

GEOMETRY_SCAN_SAMPLES = 400
""":func:`geometry_offset` decimates the event to at most this many samples."""

BOUND_TOLERANCE = 1e-6
"""A weight within this fraction of the bound's magnitude (at least 1 N) sits at the bound."""

LFM_FLAGGED_BOUNDS = (("sigma_n", "upper"), ("length_s", "upper"), ("noise_std_Nm", "upper"))
"""The latent force model's hyperparameters (:mod:`bwim.estimators.lfm`) whose maximum-likelihood
value at this bound is flagged: a component's standard deviation at its upper bound (a dynamic
load as large as the weights), a Matern length scale at its upper end (a slow load, confounded
with the static weight), a sensor's noise at its upper bound (the model explains little of the
record).  Not flagged, because clean bundled records reach them: a damping ratio at either bound
(the second mode at damping 1, a broadband rather than resonant component: ``rough_road_iso_a``,
``rough_road_iso_c``, ``speed_10ms``, ``speed_30ms``, the reference crossing at 200 Hz and 5 %
noise, ISO-A seeds 1 and 3, ISO-C seeds 1 and 2; the sinusoidal loads of ``two_moving_forces``
and ``noise_5pct`` at damping 0.005), a frequency at a bound (``noise_1pct``: the second mode at
6 Hz, the bound it shares with the first mode's range; ``problems/reference.toml`` once at 40 Hz
with damping 1, a nearly white component), a standard deviation or a noise at its lower bound (a
component or a noise the record does not need)."""

CODES = ("weight_at_bound", "weight_not_finite", "weight_not_positive", "weight_implausible",
         "fit_residual", "no_signal", "lambda_at_grid_end", "criterion_not_finite", "sparse_record", "entry_time_mismatch",
         "lfm_fit_failed", "lfm_hyperparameter_at_bound")
"""Every warning code, in the order :func:`result_warnings` checks them."""

WEIGH_CODES = ("geometry_uncertain", "axle_count_uncertain")
"""Codes of ``bwim weigh``'s traffic log (besides :data:`CODES` and the joint NLP's
:data:`bwim.estimators.geometry.CODES`):

``geometry_uncertain``: the default path's check of the detection's geometry
(:func:`bwim.weighing.check_geometry`) found the record explained clearly better at another
speed and entry time (:data:`GEOMETRY_RESIDUAL_RATIO`), and the vehicle is weighed there, but no
spurious axle explains the difference: its axles (count and spacings) were found at the wrong
speed and are uncertain (measured: two-axle trucks detected with two axles 0.9-1.0 m apart
instead of 4.26 m, gross 4.7-5.9 % light).  The gross weight is the better
figure; the axle weights and spacings are uncertain.

``axle_count_uncertain``: an axle of the vehicle (three or more axles) is not significant against
its standard error from the residual as it is (:data:`AXLE_COUNT_T`, :func:`axle_t_values`): the
record cannot separate it from its neighbours or from the dynamic loads (measured: two-axle trucks
at 25-30 m/s detected with a third axle between the two, gross within 3 %; the tridems of 3S2
trucks, the tandems of three-axle trucks above about 23 m/s).  The gross weight stands; the axle
count, the axle weights and the spacings are uncertain."""


@dataclass(frozen=True)
class ResultWarning:
    """One reason not to trust an estimate: ``code`` (one of :data:`CODES`) and ``message``, a
    sentence with the numbers and the likely cause."""

    code: str
    message: str

    def to_dict(self) -> dict:
        return {"code": self.code, "message": self.message}

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"


# ====================================================================== measures of the record
def noise_sigma(moments) -> np.ndarray:
    """Robust white-noise estimate of each sensor's moments [N m]: 1.4826 MAD(d2 Z_j) / sqrt(6)."""
    z = np.asarray(moments, dtype=float)
    if z.shape[0] < 3:
        return np.full(z.shape[1], np.nan)
    d2 = np.diff(z, n=2, axis=0)
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)
    return 1.4826 * mad / np.sqrt(6.0)


def signal_to_noise(moments) -> np.ndarray:
    """max|Z_j| / sigma_j per sensor (:func:`noise_sigma`): inf for a noise-free record, NaN for
    an all-zero sensor."""
    z = np.asarray(moments, dtype=float)
    peak = np.max(np.abs(z), axis=0)
    sigma = noise_sigma(z)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(peak > 0, np.where(sigma > 0, peak / sigma, np.inf), np.nan)


def relative_residual(measured, fitted) -> float:
    """||Z - Z_fit|| / ||Z|| over the record (NaN for an all-zero record)."""
    z = np.asarray(measured, dtype=float)
    r = z - np.asarray(fitted, dtype=float)
    scale = float(np.max(np.abs(z))) if z.size else 0.0
    if scale == 0:
        return float("nan")
    return float(np.linalg.norm(r / scale) / np.linalg.norm(z / scale))   # scaled: no overflow


def samples_on_span(problem, t) -> np.ndarray:
    """Samples of ``t`` at which each axle of the event is on the span."""
    x = problem.axle_positions(np.asarray(t, dtype=float))
    return ((x >= 0) & (x <= problem.bridge.span)).sum(axis=0)


def _relative_residuals(problem, t, z, il, offsets) -> np.ndarray:
    """Relative residual of the unconstrained least-squares fit ``Z ~ A(t - d) N`` (Eq. 3.58 with
    B = I and no bounds) for each offset ``d`` [s] of the whole event in time."""
    z = z / np.max(np.abs(z))                       # scaled: no overflow, units irrelevant
    x = problem.axle_positions((t[None, :] - np.asarray(offsets)[:, None]).ravel())
    a = il(x).reshape(len(offsets), t.size, x.shape[1], z.shape[1])            # (o, t, n, k)
    gram = np.einsum("otnk,otmk->onm", a, a)
    rhs = np.einsum("otnk,tk->on", a, z)
    zz = float(np.sum(z * z))
    out = np.empty(len(offsets))
    for o in range(len(offsets)):                   # a few small (n, n) solves
        n_hat = np.linalg.lstsq(gram[o], rhs[o], rcond=None)[0]
        out[o] = np.sqrt(max(zz - rhs[o] @ n_hat, 0.0) / zz)
    return out


def arrival_offset(problem, record, influence_lines=None) -> tuple[float, float, float]:
    """The time shift ``d`` [s] of the whole event that best explains the record, by Method I's
    unconstrained fit over a grid of shifts (:data:`ENTRY_TIME_SEARCH_FRACTION` of the time on the
    bridge either way, refined to a tenth of the grid step): ``(d, residual at d, residual at 0)``,
    relative residuals.  ``d > 0``: the record's crossing comes later than the problem says."""
    from bwim import influence

    t = np.asarray(record.t, dtype=float)
    z = np.asarray(record.measured_moments, dtype=float)
    il = influence.resolve(problem, influence_lines)
    start, end = problem.time_on_bridge
    reach = ENTRY_TIME_SEARCH_FRACTION * (end - start)
    coarse = np.linspace(-reach, reach, 121)        # contains 0
    r = _relative_residuals(problem, t, z, il, coarse)
    step = coarse[1] - coarse[0]
    fine = coarse[int(np.argmin(r))] + np.linspace(-step, step, 21)
    rf = _relative_residuals(problem, t, z, il, fine)
    best = int(np.argmin(rf))
    return float(fine[best]), float(rf[best]), float(r[60])


def _weighted_residuals(t, z, il, fixed, candidates) -> np.ndarray:
    """Residual sum of squares of the unconstrained weighted fit ``Z/sigma ~ A N/sigma`` (Eq. 3.58
    with B = diag(1/sigma_j^2) and no bounds) with the axles ``fixed`` (positions (n_t, n_f)) and
    those of one vehicle at each candidate ``(entry_time, speed, offsets)`` of ``candidates``: the
    normal equations of all candidates solved at once (a trace-relative ridge of 1e-12 keeps an
    axle that never reaches the span from making them singular)."""
    k = z.shape[1]
    b = z.T.ravel()
    nf = fixed.shape[1]
    af = (il(fixed.ravel()).reshape(t.size, nf, k).transpose(2, 0, 1).reshape(-1, nf) if nf
          else np.zeros((b.size, 0)))
    T = np.array([c[0] for c in candidates])
    v = np.array([c[1] for c in candidates])
    off = np.array([c[2] for c in candidates])                       # (c, K)
    x = v[:, None, None] * (t[None, :, None] - T[:, None, None]) - off[:, None, :]    # (c, t, K)
    nc, K = off.shape
    am = il(x.ravel()).reshape(nc, t.size, K, k).transpose(0, 3, 1, 2).reshape(nc, -1, K)
    a = np.concatenate([np.broadcast_to(af, (nc,) + af.shape), am], axis=2)           # (c, t k, n)
    at = a.transpose(0, 2, 1)
    gram = at @ a
    rhs = at @ b
    ridge = 1e-12 * np.trace(gram, axis1=1, axis2=2)[:, None, None] * np.eye(nf + K)[None]
    n_hat = np.linalg.solve(gram + ridge, rhs[..., None])[..., 0]
    return np.maximum(float(b @ b) - np.einsum("cn,cn->c", rhs, n_hat), 0.0)


def geometry_offset(t, moments, sigma, influence_lines, vehicles, index: int,
                    max_samples: int = GEOMETRY_SCAN_SAMPLES) -> tuple[float, float, float, float]:
    """How much better the record is explained with vehicle ``index``'s speed and entry time moved:
    ``(speed factor, entry shift [s], residual at the best, residual as given)``, weighted residual
    sums of squares of Method I's unconstrained fit of the whole event (Eq. 3.58, B =
    diag(1/sigma_j^2), every vehicle's axles; the others held), the record decimated to at most
    ``max_samples`` samples.

    The candidates: speed ``f v`` for ``f`` within :data:`GEOMETRY_SPEED_RANGE` and entry ``T +
    dT`` within :data:`GEOMETRY_ENTRY_FRACTION` of the crossing time ``L / v``, the axles' time
    gaps kept (the spacings scale with ``f``: the detection measures the axles' times, the
    spacings are speed x time), on a 13 x 13 grid refined twice by 5 x 5 around its best point.
    ``vehicles`` : ``(entry_time, speed, axle_offsets)`` of each vehicle of the event."""
    t = np.asarray(t, dtype=float)
    z = np.asarray(moments, dtype=float)
    step = max(1, int(np.ceil(t.size / max_samples)))
    t, z = t[::step], z[::step] / np.asarray(sigma, dtype=float)[None, :]
    sig = np.asarray(sigma, dtype=float)
    il = (lambda x: influence_lines(x) / sig)           # each gauge's column over its sigma
    fixed = [v for i, v in enumerate(vehicles) if i != index]
    xf = (np.hstack([v * (t[:, None] - T) - np.asarray(off)[None, :] for T, v, off in fixed])
          if fixed else np.zeros((t.size, 0)))
    T0, v0, off0 = vehicles[index]
    off0 = np.asarray(off0, dtype=float)
    span = float(influence_lines.extent[1])
    df, dT = GEOMETRY_SPEED_RANGE, GEOMETRY_ENTRY_FRACTION * span / v0
    given = _weighted_residuals(t, z, il, xf, [(T0, v0, off0)])[0]
    cf, cT, hf, hT, n = 1.0, 0.0, df, dT, 13
    best = given
    for _ in range(3):
        fs = cf + np.linspace(-hf, hf, n)
        ts = cT + np.linspace(-hT, hT, n)
        cand = [(T0 + s, v0 * f, off0 * f) for f in fs for s in ts]
        r = _weighted_residuals(t, z, il, xf, cand)
        i = int(np.argmin(r))
        if r[i] < best:
            best, cf, cT = float(r[i]), float(fs[i // n]), float(ts[i % n])
        hf, hT, n = 2 * hf / (n - 1), 2 * hT / (n - 1), 5
    return cf, cT, float(best), float(given)


def _correlation_time(r) -> float:
    """Integrated autocorrelation time [samples] of a residual ``r`` (n,): 1 + 2 sum of its
    autocorrelation up to the first lag where it is no longer positive (1 for white noise)."""
    x = np.asarray(r, dtype=float) - np.mean(r)
    n = x.size
    f = np.fft.rfft(x, 2 * n)
    c = np.fft.irfft(f * np.conj(f))[:n]
    if not c[0] > 0:
        return 1.0
    c = c / c[0]
    stop = np.nonzero(c <= 0)[0]
    return float(1.0 + 2.0 * np.sum(c[1:(stop[0] if stop.size else n)]))


def axle_t_values(t, moments, sigma, influence_lines, vehicles) -> list[np.ndarray]:
    """Each axle's weight over its standard error in Method I's unconstrained weighted fit of the
    event (Eq. 3.58, B = diag(1/sigma_j^2), every vehicle's axles), one array a vehicle.

    The standard errors are those of the residual as it is, not of white noise: the residual of a
    static fit of a real crossing is mostly the bridge's vibration and the dynamic axle loads,
    correlated over :data:`AXLE_HAC_BANDWIDTH` x its correlation time (measured on the benchmark
    records: 11-30 samples at 200 Hz), and the white-noise errors (the static BIC's, which counts
    every sample as independent) are several times too small.  The covariance is Newey & West's
    (1987) heteroscedasticity-and-autocorrelation-consistent sandwich ``G^-1 S G^-1`` (``G = A^T
    A``, ``S`` the Bartlett-weighted autocovariances of the scores ``sum_j a_j(t_n) r_j(t_n)``,
    the gauges at one time one observation), the bandwidth :data:`AXLE_HAC_BANDWIDTH` times the
    largest gauge's correlation time.  A t-value near 1 is an axle the record does not need.
    ``vehicles`` : ``(entry_time, speed, axle_offsets)`` of each vehicle of the event."""
    t = np.asarray(t, dtype=float)
    sig = np.asarray(sigma, dtype=float)
    z = np.asarray(moments, dtype=float) / sig[None, :]
    cols = []
    for T, v, off in vehicles:
        off = np.asarray(off, dtype=float)
        x = v * (t[:, None] - T) - off[None, :]
        cols.append(np.asarray(influence_lines(x.ravel())).reshape(t.size, off.size, -1) / sig[None, None, :])
    a = np.concatenate(cols, axis=1)                                   # (n, q, k)
    n, q, k = a.shape
    af = a.transpose(2, 0, 1).reshape(-1, q)
    gram = af.T @ af
    gram = gram + 1e-12 * np.trace(gram) * np.eye(q)
    gi = np.linalg.inv(gram)
    w = gi @ (af.T @ z.T.ravel())
    r = z - np.einsum("nqk,q->nk", a, w)                               # (n, k)
    lag = int(min(n // 4, max(1, round(AXLE_HAC_BANDWIDTH * max(_correlation_time(r[:, j]) for j in range(k))))))
    s = np.einsum("nqk,nk->nq", a, r)                                  # the scores, one row a time
    meat = s.T @ s
    for l in range(1, lag + 1):
        c = s[l:].T @ s[:-l]
        meat += (1.0 - l / (lag + 1.0)) * (c + c.T)
    se = np.sqrt(np.maximum(np.diag(gi @ meat @ gi), 1e-300))
    out, i = [], 0
    for _, _, off in vehicles:
        m = len(off)
        out.append(w[i:i + m] / se[i:i + m])
        i += m
    return out


# ====================================================================== the checks
def _kn(values) -> str:
    return ", ".join(f"{v / 1e3:.2f}" for v in np.atleast_1d(values))


def _axles(idx) -> str:
    idx = [int(i) + 1 for i in idx]
    return f"axle{'s' * (len(idx) > 1)} {', '.join(map(str, idx))}"


def _bounds_of(estimate):
    """The MHE's load bounds (lower, upper) [N] (+-inf where none), or None without bounds."""
    if estimate.method == "static":
        return None
    bounds = (estimate.details or {}).get("load_bounds_N")
    if not bounds or all(b is None for b in bounds):
        return None
    lo = -np.inf if bounds[0] is None else float(bounds[0])
    hi = np.inf if bounds[1] is None else float(bounds[1])
    return lo, hi


def _at_bound(estimate, weights) -> ResultWarning | None:
    if estimate.method == "static":
        active = (estimate.details or {}).get("active_bounds") or []
        hits = [(i, side) for i, side in enumerate(active) if side]
        source = "identification.bounds / weight_cap"
    else:
        bounds = _bounds_of(estimate)
        if bounds is None:
            return None
        hits = []
        for i, w in enumerate(weights):
            for side, b in zip(("lower", "upper"), bounds):
                if np.isfinite(b) and abs(w - b) <= BOUND_TOLERANCE * max(abs(b), abs(w), 1.0) + 1.0:
                    hits.append((i, side))
        source = "identification.nonnegative / load_cap"
    if not hits:
        return None
    parts = [f"{_axles([i])} {weights[i] / 1e3:.2f} kN at its {side} bound" for i, side in hits]
    return ResultWarning("weight_at_bound", f"{'; '.join(parts)} ({source}): the bound, not the record, "
                                            f"decided the weight")


def _weight_checks(problem, record, estimate, weights, silent: bool) -> list[ResultWarning]:
    from bwim.axle_groups import group_weights, vehicle_axles

    out = []
    no_signal = "the record holds no signal (no_signal)"
    finite = np.isfinite(weights)
    if not finite.all():
        out.append(ResultWarning("weight_not_finite", f"{_axles(np.flatnonzero(~finite))}: weight "
                                                      f"{weights[~finite].tolist()} is not a number"))
    z = np.asarray(record.measured_moments, dtype=float)
    hogging = bool(np.sum(z) < HOGGING_BALANCE * np.sum(np.abs(z)))
    vehicles = vehicle_axles(problem)
    gross = group_weights(weights, vehicles)
    low = np.flatnonzero(finite & (weights <= 0))
    low_gross = [v for v, g in enumerate(gross) if np.isfinite(g) and g <= 0]
    if low.size or low_gross:
        what = []
        if low.size:
            what.append(f"{_axles(low)} {_kn(weights[low])} kN")
        if low_gross:
            what.append("gross " + ", ".join(f"{gross[v] / 1e3:.2f}" for v in low_gross) + " kN")
        cause = (no_signal if silent else
                 "the moments are mostly negative (hogging): are the gauges wired with the wrong sign? "
                 "Sagging moments are positive (bwim.conventions)" if hogging else
                 "the record does not fit this problem's vehicle, speed or entry time")
        out.append(ResultWarning("weight_not_positive", f"{' and '.join(what)} <= 0: {cause}"))
    lo, hi = AXLE_WEIGHT_RANGE_N
    light = np.flatnonzero(finite & (weights > 0) & (weights < lo))
    heavy = np.flatnonzero(finite & (weights > hi))
    glo, ghi = GROSS_WEIGHT_RANGE_N
    light_g = [v for v, g in enumerate(gross) if 0 < g < glo]
    heavy_g = [v for v, g in enumerate(gross) if np.isfinite(g) and g > ghi]
    what = []
    if light.size:
        what.append(f"{_axles(light)} {_kn(weights[light])} kN below {lo / 1e3:g} kN")
    if heavy.size:
        what.append(f"{_axles(heavy)} {_kn(weights[heavy])} kN above {hi / 1e3:g} kN")
    for v in light_g:
        what.append(f"vehicle {v + 1}'s gross {gross[v] / 1e3:.2f} kN below {glo / 1e3:g} kN")
    for v in heavy_g:
        what.append(f"vehicle {v + 1}'s gross {gross[v] / 1e3:.2f} kN above {ghi / 1e3:g} kN")
    if what:
        if silent:
            cause = no_signal
        elif light.size or light_g:
            cause = "are the moments in kN m? The record must be in N m"
        else:
            cause = ("are the moments in N mm, or is this the record of another vehicle (more axles, "
                     "another speed)?")
        out.append(ResultWarning("weight_implausible", f"{'; '.join(what)}: {cause}"))
    return out


def _fit_check(record, estimate) -> ResultWarning | None:
    from bwim.scoring import on_times

    if estimate.fitted_moments is None:
        return None
    t = record.t if estimate.t is None else np.asarray(estimate.t, dtype=float)
    z = on_times(np.asarray(record.t, dtype=float), np.asarray(record.measured_moments, dtype=float), t)
    if not np.any(z):
        return None                                    # no signal: flagged as such
    rel = relative_residual(z, estimate.fitted_moments)
    limit = MAX_RELATIVE_RESIDUAL if estimate.method == "static" else MAX_RELATIVE_RESIDUAL_METHOD_TWO
    if np.isfinite(rel) and rel <= limit:
        return None
    return ResultWarning("fit_residual", f"relative residual ||Z - Z_fit|| / ||Z|| = {rel:.3f} above "
                                         f"{limit:g}: the model does not explain the record (another "
                                         f"vehicle, speed or entry time, or wrong influence lines?)")


def _signal_check(record, sparse: bool) -> tuple[ResultWarning | None, bool]:
    """The ``no_signal`` warning (or None) and whether no sensor has a signal at all."""
    z = np.asarray(record.measured_moments, dtype=float)
    peak = np.max(np.abs(z), axis=0)
    if not np.any(peak > 0):
        return ResultWarning("no_signal", "the record is zero throughout: no crossing was measured"), True
    if sparse:
        return None, False          # the noise estimate sees the signal's curvature: not used
    snr = signal_to_noise(z)
    weak = np.flatnonzero(~(snr >= MIN_SIGNAL_TO_NOISE))
    if not weak.size:
        return None, False
    parts = [f"M_{j + 1} " + ("zero throughout" if peak[j] == 0 else f"peak / noise = {snr[j]:.1f}")
             for j in weak]
    silent = weak.size == z.shape[1]
    cause = ("no crossing in the record, or the wrong record?" if silent else
             "dead or disconnected gauge(s)?")
    return ResultWarning("no_signal", f"{', '.join(parts)} (below {MIN_SIGNAL_TO_NOISE:g}): the signal is "
                                      f"indistinguishable from noise; {cause}"), silent


def _arrival_check(problem, record, influence_lines) -> ResultWarning | None:
    offset, best, given = arrival_offset(problem, record, influence_lines)
    if not (best < ENTRY_TIME_RESIDUAL_RATIO * given):
        return None
    when = "later" if offset > 0 else "earlier"
    entry = ", ".join(f"{p.entry_time:g}" for p in problem.passages)
    return ResultWarning("entry_time_mismatch",
                         f"the record fits the crossing best {abs(offset) * 1e3:.0f} ms {when} than the "
                         f"problem's entry_time ({entry} s): Method I's residual {best:.3f} there against "
                         f"{given:.3f} at the given time (below {ENTRY_TIME_RESIDUAL_RATIO:g} x); is the "
                         f"record's clock or the entry time off? The weights move with it")


def _lambda_checks(record, estimate) -> list[ResultWarning]:
    sel = estimate.lambda_selection
    if sel is None or sel.rule == "given" or not sel.grid:
        return []
    out = []
    values = {"gcv": sel.gcv} if sel.rule == "gcv" else {"residual norm": sel.residual_norms,
                                                         "solution norm": sel.solution_norms}
    for name, v in values.items():
        v = np.asarray(v, dtype=float)
        bad = ~np.isfinite(v)
        if bad.any():
            out.append(ResultWarning("criterion_not_finite",
                                     f"{sel.rule}: the {name} is not finite at {int(bad.sum())} of "
                                     f"{v.size} lambdas (e.g. lambda = {sel.grid[int(np.argmax(bad))]:g}): "
                                     f"lambda = {sel.chosen:g} was not chosen by the criterion"))
    grid = np.asarray(sel.grid, dtype=float)
    end = "lower" if sel.chosen <= grid[0] else "upper" if sel.chosen >= grid[-1] else None
    if end == "lower" and np.all(signal_to_noise(record.measured_moments) >= NOISE_FREE_SIGNAL_TO_NOISE):
        end = None                  # noise free: the least regularisation is the right answer
    if end is not None:
        out.append(ResultWarning("lambda_at_grid_end",
                                 f"{sel.rule} chose lambda = {sel.chosen:g}, the {end} end of its grid "
                                 f"{grid[0]:g}..{grid[-1]:g}: the criterion's optimum may lie beyond "
                                 f"(widen identification.lambda_grid, or check the record)"))
    return out


def _sparse_checks(problem, record, estimate) -> list[ResultWarning]:
    t = np.asarray(record.t, dtype=float)
    on = samples_on_span(problem, t)
    out = []
    few = np.flatnonzero(on < MIN_SAMPLES_ON_SPAN)
    if few.size:
        out.append(ResultWarning("sparse_record",
                                 f"{_axles(few)} on the span for only {', '.join(map(str, on[few]))} "
                                 f"sample(s) (fewer than {MIN_SAMPLES_ON_SPAN}; {t.size} samples in all): "
                                 f"too few to determine the weights; sample faster"))
    if estimate.method != "static" and t.size >= 2:
        from bwim.model.bridge import beam_for

        fs = 1.0 / float(np.median(np.diff(t)))
        modes = int((estimate.details or {}).get("modes") or 0)
        f1 = float(beam_for(problem.bridge).natural_frequencies[0])
        if fs < NYQUIST_FACTOR * f1:
            kept = f"the first {modes} modes" if modes else "all FE modes"
            out.append(ResultWarning("sparse_record",
                                     f"sampling rate {fs:g} Hz below {NYQUIST_FACTOR:g} x the bridge's "
                                     f"first natural frequency {f1:.3g} Hz: Method II's model ({kept}) "
                                     f"resolves none of its modes from this record"))
    return out


def _lfm_checks(estimate) -> list[ResultWarning]:
    d = estimate.details or {}
    if estimate.method != "lfm" or d.get("lfm_hyperparameter_rule") != "maximum likelihood":
        return []
    out = []
    if d.get("lfm_fit_fallback"):
        out.append(ResultWarning("lfm_fit_failed",
                                 f"the hyperparameter fit failed ({', '.join(d.get('lfm_fit_statuses') or [])}): "
                                 f"the loads and intervals use the start values (the middle of the bounds); "
                                 f"a record too short or too noisy for the load spectrum? Give "
                                 f"identification.lfm_hyperparameters"))
    hits = [(n, side) for n, side in zip(d.get("lfm_hyperparameters_at_bound") or [],
                                         d.get("lfm_hyperparameter_bound_sides") or [])
            if (n.split(" ")[-1], side) in LFM_FLAGGED_BOUNDS]
    if hits and not d.get("lfm_fit_fallback"):
        out.append(ResultWarning("lfm_hyperparameter_at_bound",
                                 f"{'; '.join(f'{n} at its {side} bound' for n, side in hits)}: the record's "
                                 f"load spectrum or noise lies outside the prior's range (widen the "
                                 f"identification.lfm_*_bounds, or check the record)"))
    return out


def result_warnings(problem, record, estimate, influence_lines=None) -> tuple[ResultWarning, ...]:
    """The warnings the record raises against ``estimate`` (empty when nothing is wrong).

    Checked, in the order of :data:`CODES`: a weight at a bound (Method I's active bounds, the
    MHE's load bounds); a weight or a vehicle's gross not finite, <= 0 or outside
    :data:`AXLE_WEIGHT_RANGE_N` / :data:`GROSS_WEIGHT_RANGE_N`; the relative residual above
    :data:`MAX_RELATIVE_RESIDUAL` (Method II: :data:`MAX_RELATIVE_RESIDUAL_METHOD_TWO`); a sensor's
    signal-to-noise ratio below :data:`MIN_SIGNAL_TO_NOISE` or an all-zero record; Method II's
    lambda at an end of its grid or its criterion not finite; an axle on the span for fewer than
    :data:`MIN_SAMPLES_ON_SPAN` samples, or (Method II) a sampling rate under
    :data:`NYQUIST_FACTOR` times the bridge's first natural frequency; the record explained
    clearly better with the crossing moved in time (:data:`ENTRY_TIME_RESIDUAL_RATIO`, checked with
    ``influence_lines``, :func:`bwim.influence.resolve`'s argument, when the record has a signal);
    the latent force model's hyperparameter fit failed (its start values used) or ended with a
    hyperparameter at one of :data:`LFM_FLAGGED_BOUNDS`.
    """
    weights = np.asarray(estimate.axle_weights, dtype=float)
    sparse = _sparse_checks(problem, record, estimate)
    signal, silent = _signal_check(record, sparse=bool(sparse))
    out = [_at_bound(estimate, weights)]
    out += _weight_checks(problem, record, estimate, weights, silent)
    out.append(_fit_check(record, estimate))
    out.append(signal)
    out += _lambda_checks(record, estimate)
    out += sparse
    if not (silent or sparse or signal):
        out.append(_arrival_check(problem, record, influence_lines))
    out += _lfm_checks(estimate)
    return tuple(w for w in out if w is not None)
