"""Unit tests of bwim.model.road: ISO 8608 profiles checked by their estimated spectrum, CSV profiles."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from bwim.model.road import (DEFAULT_SPACING, RoadProfile, iso8608_psd, iso8608_road, read_road_csv,
                       smooth_road)

# ISO 8608 class values G_d(n0), n0 = 0.1 cycle/m, in 1e-6 m^3 (ERRATA.md)
CLASS_VALUES = {"A": 16, "B": 64, "C": 256, "D": 1024, "E": 4096, "F": 16384, "G": 65536, "H": 262144}


def welch_psd(road_class, seeds, length=800.0):
    """One-sided displacement PSD [m^3] averaged over seeds (Welch, Hann window)."""
    psds = []
    for seed in seeds:
        prof = iso8608_road(road_class, seed, 0.0, length)
        spacing = np.diff(prof.x)[0]
        f, p = scipy.signal.welch(prof.r, fs=1.0 / spacing, nperseg=4096)
        psds.append(p)
    return f, np.mean(psds, axis=0)


@pytest.mark.parametrize("road_class", ["A", "C", "E", "H"])
def test_iso8608_psd_matches_class_value_and_slope(road_class):
    f, p = welch_psd(road_class, seeds=range(8))
    band = (f >= 0.02) & (f <= 2.0)  # wavelengths 0.5-50 m: what a vehicle feels
    slope, intercept = np.polyfit(np.log10(f[band] / 0.1), np.log10(p[band]), 1)
    g0 = CLASS_VALUES[road_class] * 1e-6
    assert slope == pytest.approx(-2.0, abs=0.1)
    assert 10**intercept == pytest.approx(g0, rel=0.25)
    # and point by point over the band, in octave-averaged bins
    expected = np.zeros_like(f)
    expected[1:] = g0 * (f[1:] / 0.1) ** -2
    for lo in (0.02, 0.04, 0.08, 0.16, 0.32, 0.64, 1.28):
        sel = (f >= lo) & (f < 2 * lo)
        assert p[sel].mean() == pytest.approx(expected[sel].mean(), rel=0.25)


def test_iso8608_profile_variance_equals_integral_of_psd():
    # each harmonic i carries variance G_d(n_i) dn: the variance is their sum
    prof = iso8608_road("C", 5, 0.0, 300.0)
    n_points = prof.x.size
    spacing = np.diff(prof.x)[0]
    dn = 1.0 / (n_points * spacing)
    n = dn * np.arange(1, n_points // 2)
    expected = np.sum(256e-6 * (n / 0.1) ** -2 * dn)
    # mean over the full period of the generated grid (orthogonal harmonics): exact
    assert np.mean(prof.r**2) == pytest.approx(expected, rel=1e-10)
    assert abs(np.mean(prof.r)) < 1e-12


def test_iso8608_psd_function_gives_class_values_at_reference_frequency():
    for k, v in CLASS_VALUES.items():
        assert iso8608_psd(k, 0.1) == pytest.approx(v * 1e-6, rel=1e-14)
        assert iso8608_psd(f"ISO-{k}", 0.2) == pytest.approx(v * 1e-6 / 4, rel=1e-14)


def test_each_class_is_four_times_the_previous_in_psd_and_twice_in_rms():
    classes = list(CLASS_VALUES)
    n = np.array([0.05, 0.1, 1.0])
    for lo, hi in zip(classes, classes[1:]):
        np.testing.assert_allclose(iso8608_psd(hi, n) / iso8608_psd(lo, n), 4.0, rtol=1e-14)
        r_lo = iso8608_road(lo, 3, 0.0, 100.0).r
        r_hi = iso8608_road(hi, 3, 0.0, 100.0).r
        assert np.std(r_hi) / np.std(r_lo) == pytest.approx(2.0, rel=1e-12)


def test_profile_is_deterministic_for_a_seed_and_differs_across_seeds():
    a = iso8608_road("B", 11, -20.0, 60.0)
    b = iso8608_road("B", 11, -20.0, 60.0)
    c = iso8608_road("B", 12, -20.0, 60.0)
    np.testing.assert_array_equal(a.r, b.r)
    np.testing.assert_array_equal(a.x, b.x)
    assert not np.allclose(a.r, c.r)
    assert np.corrcoef(a.r, c.r)[0, 1] < 0.9


def test_generated_profile_covers_the_requested_stretch_on_a_regular_grid():
    prof = iso8608_road("ISO-D", 2, -12.3, 45.6)
    assert prof.x[0] == pytest.approx(-12.3)
    assert prof.x[-1] >= 45.6
    np.testing.assert_allclose(np.diff(prof.x), DEFAULT_SPACING, rtol=1e-9)
    prof.check_covers(-12.3, 45.6)
    # the spline passes through the samples
    np.testing.assert_allclose(prof.elevation(prof.x[100:110]), prof.r[100:110], atol=1e-15)


def test_spline_slope_equals_finite_difference():
    prof = iso8608_road("C", 4, 0.0, 50.0)
    xs = np.random.default_rng(0).uniform(1.0, 49.0, 40)
    h = 1e-6
    fd = (prof.elevation(xs + h) - prof.elevation(xs - h)) / (2 * h)
    np.testing.assert_allclose(prof.slope(xs), fd, rtol=1e-5, atol=1e-8)


def test_slope_of_a_measured_smooth_curve_matches_its_derivative():
    x = np.linspace(0.0, 40.0, 801)
    prof = RoadProfile(x, 0.01 * np.sin(0.3 * x), name="sine")
    xs = np.linspace(2.0, 38.0, 17)
    np.testing.assert_allclose(prof.slope(xs), 0.003 * np.cos(0.3 * xs), atol=1e-8)
    np.testing.assert_allclose(prof.elevation(xs), 0.01 * np.sin(0.3 * xs), atol=1e-9)


def test_smooth_road_is_flat_and_covers_its_stretch():
    prof = smooth_road(-5.0, 40.0)
    assert prof.is_smooth
    np.testing.assert_array_equal(prof.elevation([-5.0, 0.0, 17.3, 40.0]), 0.0)
    np.testing.assert_array_equal(prof.slope([0.0, 17.3]), 0.0)
    prof.check_covers(-5.0, 40.0)
    assert not iso8608_road("A", 1, 0.0, 10.0).is_smooth


@pytest.mark.parametrize("x_min, x_max", [(-6.0, 30.0), (-5.0, 40.5), (-10.0, 50.0)])
def test_check_covers_raises_for_a_stretch_outside_the_profile(x_min, x_max):
    prof = smooth_road(-5.0, 40.0)
    with pytest.raises(ValueError, match="covers"):
        prof.check_covers(x_min, x_max)


@pytest.mark.parametrize("bad", ["Z", "ISO-I", "ISO-", "smooth", ""])
def test_unknown_class_raises_naming_road_profile(bad):
    with pytest.raises(ValueError, match=r"road\.profile"):
        iso8608_road(bad, 1, 0.0, 10.0)
    with pytest.raises(ValueError, match=r"road\.profile"):
        iso8608_psd(bad, 0.1)


def test_lowercase_class_names_are_accepted():
    np.testing.assert_array_equal(iso8608_road("iso-b", 1, 0.0, 10.0).r, iso8608_road("B", 1, 0.0, 10.0).r)


# ----------------------------------------------------------------------------- CSV profiles
def write(path, text):
    path.write_text(text)
    return path


def test_csv_profile_is_read(tmp_path):
    x = np.linspace(-10.0, 50.0, 121)
    r = 0.002 * np.cos(0.5 * x)
    lines = ["x, r"] + [f"{float(a)!r}, {float(b)!r}" for a, b in zip(x, r)]
    prof = read_road_csv(write(tmp_path / "road.csv", "\n".join(lines) + "\n"))
    np.testing.assert_array_equal(prof.x, x)
    np.testing.assert_array_equal(prof.r, r)
    np.testing.assert_allclose(prof.elevation(x), r, atol=1e-15)
    prof.check_covers(-10.0, 50.0)
    with pytest.raises(ValueError):
        prof.check_covers(-11.0, 50.0)


def test_csv_profile_with_byte_order_mark_is_read(tmp_path):
    path = tmp_path / "bom.csv"
    path.write_bytes(b"\xef\xbb\xbfx,r\n0,0.001\n1,0.002\n2,0.0\n")
    np.testing.assert_array_equal(read_road_csv(path).r, [0.001, 0.002, 0.0])


@pytest.mark.parametrize("text, what", [
    ("pos,elev\n0,0\n1,0\n", "header"),
    ("x\n0\n1\n", "header"),
    ("r,x\n0,0\n1,0\n", "header"),
    ("x,r\n0,0\n2,0\n1,0\n", "increasing"),
    ("x,r\n0,0\n1,0\n1,0.1\n", "increasing"),
    ("x,r\n0,0\n1,nan\n2,0\n", "finite"),
    ("x,r\n0,0\nnan,0\n2,0\n", "finite"),
    ("x,r\n0,0\n1,abc\n", "convert"),
    ("x,r\n", "no data"),
    ("x,r\n0,0\n", ">= 2"),
])
def test_bad_csv_profile_raises_naming_road_profile(tmp_path, text, what):
    path = write(tmp_path / "bad.csv", text)
    with pytest.raises(ValueError, match=r"road\.profile") as info:
        read_road_csv(path)
    assert what in str(info.value)
    assert "bad.csv" in str(info.value)


def test_missing_csv_raises_naming_road_profile(tmp_path):
    with pytest.raises(ValueError, match=r"road\.profile.*does not exist"):
        read_road_csv(tmp_path / "nope.csv")
