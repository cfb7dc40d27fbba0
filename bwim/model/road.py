"""Road profiles (chapter section 3.2.4): smooth, ISO 8608 random, or read from a CSV file.

A profile is the road's elevation r(x) [m], positive upward, over a stretch of road that must
contain every position an axle visits (approach and exit included).  It is stored on a regular
grid and interpolated by a cubic spline, so that r and its slope dr/dx are continuous; the
interaction needs both (the tyre-damper sees r' = v dr/dx, ERRATA.md on Eq. 3.49).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
import warnings

import numpy as np
import scipy.interpolate

from bwim.validation import check_finite_array, check_positive, first_non_increasing, shown

REFERENCE_SPATIAL_FREQUENCY = 0.1
"""n_0 [cycle/m] of ISO 8608 (Eq. 3.41)."""

WAVINESS = 2.0
"""Exponent w (alpha of Eq. 3.41) of the ISO 8608 classes."""

ISO8608_CLASSES = {  # G_d(n_0) [m^3], geometric mean of each class (ERRATA.md)
    "A": 16e-6, "B": 64e-6, "C": 256e-6, "D": 1024e-6,
    "E": 4096e-6, "F": 16384e-6, "G": 65536e-6, "H": 262144e-6,
}

DEFAULT_SPACING = 0.05
"""Grid spacing Delta [m] of generated profiles: wavelengths down to 0.1 m."""


def iso8608_psd(road_class: str, n) -> np.ndarray:
    """One-sided displacement PSD G_d(n) = G_d(n_0) (n/n_0)^-2 [m^3] of an ISO 8608 class (Eq. 3.41)."""
    g0 = _class_value(road_class)
    n = np.asarray(n, dtype=float)
    return g0 * (n / REFERENCE_SPATIAL_FREQUENCY) ** (-WAVINESS)


def _class_value(road_class: str) -> float:
    key = str(road_class).upper().removeprefix("ISO-")
    if key not in ISO8608_CLASSES:
        raise ValueError(
            f"road.profile: unknown ISO 8608 class {shown(road_class)}; use one of "
            f"{', '.join('ISO-' + k for k in ISO8608_CLASSES)}")
    return ISO8608_CLASSES[key]


@dataclass(frozen=True)
class RoadProfile:
    """A road elevation profile r(x) [m] sampled at positions ``x`` [m] (strictly increasing)."""

    x: np.ndarray
    r: np.ndarray
    name: str = "profile"

    def __post_init__(self):
        x = check_finite_array(f"road ({self.name}) x", self.x)
        r = check_finite_array(f"road ({self.name}) r", self.r)
        if x.ndim != 1 or x.shape != r.shape or x.size < 2:
            raise ValueError(f"road ({self.name}): x and r must be 1-D of equal length >= 2, "
                             f"got {x.shape} and {r.shape}")
        i = first_non_increasing(x)
        if i is not None:
            raise ValueError(f"road ({self.name}): x must be strictly increasing; x[{i}]={x[i]}, "
                             f"x[{i + 1}]={x[i + 1]}")
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "r", r)
        object.__setattr__(self, "_spline", scipy.interpolate.CubicSpline(x, r))

    @property
    def is_smooth(self) -> bool:
        return bool(np.all(self.r == 0))

    def check_covers(self, x_min: float, x_max: float) -> None:
        """Raise if the profile does not contain [x_min, x_max] (the stretch the axles visit)."""
        if x_min < self.x[0] - 1e-9 or x_max > self.x[-1] + 1e-9:
            raise ValueError(
                f"road.profile ({self.name}) covers x = {self.x[0]:g}..{self.x[-1]:g} m but the axles visit "
                f"x = {x_min:g}..{x_max:g} m (approach included)")

    def elevation(self, x) -> np.ndarray:
        """r(x) [m], positive upward."""
        return self._spline(np.asarray(x, dtype=float))

    def slope(self, x) -> np.ndarray:
        """dr/dx [-]."""
        return self._spline(np.asarray(x, dtype=float), 1)


def smooth_road(x_min: float, x_max: float) -> RoadProfile:
    """A perfectly smooth road over [x_min, x_max]."""
    return RoadProfile(np.array([x_min, x_max], dtype=float), np.zeros(2), name="smooth")


def iso8608_road(road_class: str, seed: int, x_min: float, x_max: float,
                 spacing: float = DEFAULT_SPACING) -> RoadProfile:
    """A random ISO 8608 profile of ``road_class`` ('A'..'H' or 'ISO-A'..) over [x_min, x_max].

    Sum of harmonics (Eq. 3.42 with the amplitude of ERRATA.md) ::

        r(x) = sum_i sqrt(2 G_d(n_i) dn) cos(2 pi n_i (x - x_min) + theta_i),  n_i = i dn,

    with theta_i uniform on [0, 2 pi) from ``numpy.random.default_rng(seed)``, evaluated by an
    inverse FFT on a grid of ``2^k`` points of ``spacing`` covering the stretch, so that
    dn = 1 / (2^k spacing).  Each harmonic has variance G_d dn: the one-sided PSD is G_d(n).
    """
    g0 = _class_value(road_class)
    check_positive("road.spacing", spacing)
    if not x_max > x_min:
        raise ValueError(f"road: x_max ({x_max}) must exceed x_min ({x_min})")
    n_points = 1 << int(np.ceil(np.log2((x_max - x_min) / spacing + 2)))
    n_points = max(n_points, 1024)
    dn = 1.0 / (n_points * spacing)
    rng = np.random.default_rng(seed)
    i = np.arange(1, n_points // 2)
    theta = rng.uniform(0.0, 2 * np.pi, size=i.size)
    amplitude = np.sqrt(2.0 * g0 * (i * dn / REFERENCE_SPATIAL_FREQUENCY) ** (-WAVINESS) * dn)
    spectrum = np.zeros(n_points // 2 + 1, dtype=complex)
    spectrum[1: n_points // 2] = amplitude * np.exp(1j * theta)
    # irfft(c)[k] = (2/N) Re sum_i c_i e^{2 pi i ik/N}: scale by N/2 to get the sum of cosines
    r = np.fft.irfft(spectrum, n=n_points) * (n_points / 2.0)
    x = x_min + spacing * np.arange(n_points)
    return RoadProfile(x, r, name=f"ISO-{str(road_class).upper().removeprefix('ISO-')} seed {seed}")


def read_road_csv(path) -> RoadProfile:
    """A measured profile from a CSV file with a header and columns ``x, r`` [m] (r upward)."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"road.profile: file {shown(str(path))} does not exist")
    if path.is_dir():
        raise ValueError(f"road.profile: {shown(str(path))} is a folder, not a CSV file")
    try:
        with path.open(encoding="utf-8-sig") as fh:  # tolerate the byte-order mark spreadsheets write
            header = [h.strip() for h in fh.readline().split(",")]
    except UnicodeDecodeError as exc:
        raise ValueError(f"road.profile: {shown(str(path))} is not UTF-8 text (byte "
                         f"{exc.object[exc.start]:#04x} at offset {exc.start})") from None
    if header[:2] != ["x", "r"]:
        raise ValueError(f"road.profile: {path} must have the header 'x, r', got {shown(header)}")
    # every error below names road.profile and the file, whatever numpy or RoadProfile found
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "empty input file": reported below
            data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, encoding="utf-8-sig")
    except ValueError as exc:
        raise ValueError(f"road.profile: {path}: {exc}") from None
    if data.size == 0:
        raise ValueError(f"road.profile: {path} has no data rows")
    if data.shape[1] < 2:
        raise ValueError(f"road.profile: {path} has fewer than two columns")
    try:
        return RoadProfile(data[:, 0], data[:, 1], name=str(path))
    except ValueError as exc:
        raise ValueError(f"road.profile: {exc}") from None
