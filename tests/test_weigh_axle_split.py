"""The default weighing path's test of each axle against the residual as it is (bwim.trust.axle_t_values,
step 3 of bwim.weighing.check_geometry): an extra axle the record does not need is dropped or
flagged ``axle_count_uncertain``; a real tandem is kept unflagged.

Truth: synthetic events from the weighing problem's own influence lines (Eq. 3.57), static axle
loads plus AR(1) noise (the correlated residual of a real crossing: correlation time
(1 + phi) / (1 - phi) samples), whose estimator covariance is known in closed form.
"""
from __future__ import annotations

import numpy as np
import pytest

import bwim.trust as trust
from bwim.influence import resolve
from bwim.trust import WEIGH_CODES, axle_t_values

from test_weigh_geometry_check import PROBLEM, SENSORS, T0, FS, detected, weigh


def ar1(n, k, phi, rng):
    e = rng.standard_normal((n, k)) * np.sqrt(1 - phi ** 2)
    x = np.empty((n, k))
    x[0] = rng.standard_normal(k)
    for i in range(1, n):
        x[i] = phi * x[i - 1] + e[i]
    return x                                            # unit variance


def event(speed, spacings, weights, noise=0.02, phi=0.9, seed=3):
    from bwim.record import Record

    il = resolve(PROBLEM, None)
    off = np.concatenate([[0.0], np.cumsum(spacings)])
    t = np.arange(0.0, T0 + (30.0 + off[-1]) / speed + 1.0, 1.0 / FS)
    x = speed * (t[:, None] - T0) - off[None, :]
    a = il(x.ravel()).reshape(t.size, off.size, -1)
    z = np.einsum("tnk,n->tk", a, np.asarray(weights, float))
    sigma = noise * np.max(np.abs(z), axis=0)
    z = z + ar1(t.size, len(SENSORS), phi, np.random.default_rng(seed)) * sigma[None, :]
    return Record(t=t, measured_moments=z, sensor_positions=SENSORS), sigma, a


def test_axle_t_values_follow_the_closed_form_covariance_of_correlated_noise():
    phi, w = 0.9, np.array([60e3, 90e3])
    rec, sigma, a = event(20.0, (4.26,), w, phi=phi)
    t_hac = axle_t_values(rec.t, rec.measured_moments, sigma, resolve(PROBLEM, None),
                          [(T0, 20.0, np.array([0.0, 4.26]))])[0]
    # truth: cov = G^-1 A^T Omega A G^-1, Omega_ij = phi^|i-j| per gauge, dense, independent of the code
    n = rec.t.size
    omega = phi ** np.abs(np.subtract.outer(np.arange(n), np.arange(n)))
    aw = a / sigma[None, None, :]                                    # (n, axles, gauges)
    g = np.einsum("nqk,npk->qp", aw, aw)
    meat = sum(aw[:, :, j].T @ omega @ aw[:, :, j] for j in range(len(SENSORS)))
    gi = np.linalg.inv(g)
    z = rec.measured_moments / sigma[None, :]
    w_hat = np.linalg.lstsq(aw.transpose(2, 0, 1).reshape(-1, 2), z.T.ravel(), rcond=None)[0]
    t_true = w_hat / np.sqrt(np.diag(gi @ meat @ gi))
    t_white = w_hat / np.sqrt(np.diag(gi))
    # Bartlett's estimate is biased low at this correlation (the t-values high): within 2.5x
    assert np.all(t_hac > t_true) and np.all(t_hac < 2.5 * t_true)
    assert np.all(t_white > 3 * t_true) and np.all(t_white > 2 * t_hac)   # what white noise would claim


def test_an_extra_axle_the_record_does_not_need_is_dropped(monkeypatch):
    w = (60e3, 90e3)
    rec, sigma, _ = event(27.0, (4.26,), w)
    det = detected(27.0, T0, (2.1, 2.16), (55e3, 15e3, 85e3), sigma)      # an extra middle axle
    monkeypatch.setattr(trust, "LIGHT_AXLE_FRACTION", -1.0)          # step 2 off (weights >= 0): the new rule alone
    monkeypatch.setattr(trust, "AXLE_DROP_T", -np.inf)
    unchecked = weigh(rec, det, sigma)
    assert unchecked["axles"] == 3 and "axle_count_uncertain" in unchecked["warnings"]   # kept, flagged
    monkeypatch.setattr(trust, "AXLE_DROP_T", 3.0)
    row = weigh(rec, det, sigma)
    assert row["axles"] == 2 and row["warnings"] == ()
    assert row["spacings_m"] == pytest.approx((4.26,), abs=1e-9)
    assert row["gross_weight_N"] == pytest.approx(sum(w), rel=0.02)


def test_an_axle_below_five_standard_errors_is_flagged_axle_count_uncertain(monkeypatch):
    rec, sigma, _ = event(27.0, (2.1, 2.16), (60e3, 4e3, 90e3))       # t of the middle axle about 2
    det = detected(27.0, T0, (2.1, 2.16), (55e3, 15e3, 85e3), sigma)
    for name in ("AXLE_DROP_T", "LIGHT_AXLE_FRACTION", "LIGHT_AXLE_T"):   # the count rule alone
        monkeypatch.setattr(trust, name, -np.inf)
    row = weigh(rec, det, sigma)
    assert row["axles"] == 3 and "axle_count_uncertain" in row["warnings"]
    assert "axle_count_uncertain" in WEIGH_CODES


def test_a_light_axle_kept_by_the_information_criterion_but_barely_significant_is_flagged(monkeypatch):
    rec, sigma, _ = event(27.0, (2.1, 2.16), (60e3, 8e3, 90e3))       # t of the middle axle about 6
    det = detected(27.0, T0, (2.1, 2.16), (55e3, 15e3, 85e3), sigma)
    row = weigh(rec, det, sigma)
    assert row["axles"] == 3 and row["warnings"] == ("axle_count_uncertain",)
    monkeypatch.setattr(trust, "LIGHT_AXLE_T", 0.0)
    assert weigh(rec, det, sigma)["warnings"] == ()                  # not by the other rules


def test_a_real_tandem_on_correlated_noise_is_kept_unflagged():
    w = (70e3, 85e3, 85e3)
    rec, sigma, _ = event(25.0, (4.6, 1.3), w)
    row = weigh(rec, detected(25.0, T0, (4.6, 1.3), (60e3, 80e3, 80e3), sigma), sigma)
    assert row["axles"] == 3 and row["warnings"] == ()
    assert row["axle_weights_N"] == pytest.approx(w, rel=0.1)
