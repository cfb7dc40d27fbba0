"""COST 323 accuracy classes against hand-worked examples.

The hand values use printed Student quantiles (t_{9,0.975} = 2.262157, t_{29,0.975} = 2.045230,
t_{99,0.975} = 1.984217, t_{999,0.975} = 1.962341) and the normal CDF written with math.erf, not the
scipy calls the module makes.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from bwim.studies import cost323


def phi(x):
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def sample(mean, std, n, seed=0):
    """n values with exactly this mean and (ddof=1) standard deviation."""
    z = np.random.default_rng(seed).standard_normal(n)
    z = (z - z.mean()) / z.std(ddof=1)
    return mean + std * z


def test_tolerance_table_is_the_specification_table():
    # COST 323 Table 2 (gross weight, group of axles, single axle, axle of a group)
    assert cost323.CLASSES[:6] == ("A(5)", "B+(7)", "B(10)", "C(15)", "D+(20)", "D(25)")
    assert cost323.TOLERANCES["gross"][:6] == (5, 7, 10, 15, 20, 25)
    assert cost323.TOLERANCES["group"][:6] == (7, 10, 13, 18, 23, 28)
    assert cost323.TOLERANCES["single"][:6] == (8, 11, 15, 20, 25, 30)
    assert cost323.TOLERANCES["axle_of_group"][:6] == (10, 14, 20, 25, 30, 35)


@pytest.mark.parametrize("n, conditions, env, t, u, f", [
    (10, "r1", "I", 2.262157, 2.675, 1.0),
    (30, "RII", "I", 2.045230, 2.0, 1.0),
    (100, "r2", "III", 1.984217, 2.36, 1.1),
    (10, "RI", "II", 2.262157, 2.155, 1.05),
])
def test_pi0_is_the_normal_approximation_of_the_specification(n, conditions, env, t, u, f):
    hand = 2.0 * phi(u / f - t / math.sqrt(n)) - 1.0
    assert cost323.pi0(n, conditions, env) == pytest.approx(hand, abs=2e-6)


def test_pi0_at_ten_results_is_the_round_specification_value():
    # the constants make pi0(n = 10, environment I) 95, 90, 85, 80 % for r1, r2, RI, RII (to 0.1)
    got = [cost323.pi0(10, c, "I") for c in ("r1", "r2", "RI", "RII")]
    np.testing.assert_allclose(got, [0.95, 0.90, 0.85, 0.80], atol=1.5e-3)
    # and it grows with n towards 2 Phi(u_inf) - 1
    assert cost323.pi0(10) < cost323.pi0(100) < cost323.pi0(10000) < 2 * phi(2.0) - 1


def test_unbiased_sample_classes_by_hand():
    # m = 0, s = 4.2 %, n = 1000, RII / I: pi0 = 2 Phi(2 - 1.962341/sqrt(1000)) - 1 = 0.94737;
    # pi(delta) = 2 T(delta/4.2 - 0.06205) - 1: gross 7 % -> 0.891 (no), 10 % -> 0.980 (yes);
    # single axle 8 % -> 0.935 (no), 11 % -> 0.989 (yes); delta_min = 4.2 (1.9403 + 0.0621) = 8.41
    e = sample(0.0, 4.2, 1000)
    pi0 = 2 * phi(2.0 - 1.962341 / math.sqrt(1000)) - 1
    gross = cost323.classify(e, "gross", "RII", "I")
    assert gross.pi0 == pytest.approx(pi0, abs=1e-5)
    assert gross.cls == "B(10)" and gross.delta == 10
    assert gross.delta_min == pytest.approx(8.41, abs=0.02)
    assert cost323.confidence_level(7.0, 0.0, 4.2, 1000) == pytest.approx(0.891, abs=0.002)
    assert cost323.confidence_level(10.0, 0.0, 4.2, 1000) == pytest.approx(0.980, abs=0.002)
    single = cost323.classify(e, "single", "RII", "I")
    assert single.cls == "B+(7)" and single.delta == 11


def test_a_bias_costs_a_class():
    # m = 6 %, s = 0.5 %, n = 100, r1 / I: pi0 = 2 Phi(2.675 - 0.19842) - 1 = 0.98673; at 7 %
    # pi = T(2 - 0.198) + T(26 - 0.198) - 1 = 0.963 < pi0, at 10 % pi ~ 1: B(10). Unbiased: A(5).
    biased = cost323.classify(sample(6.0, 0.5, 100), "gross", "r1", "I")
    assert biased.pi0 == pytest.approx(2 * phi(2.675 - 1.984217 / 10) - 1, abs=1e-5)
    assert cost323.confidence_level(7.0, 6.0, 0.5, 100) == pytest.approx(0.963, abs=0.002)
    assert biased.cls == "B(10)"
    assert cost323.classify(sample(0.0, 0.5, 100), "gross", "r1", "I").cls == "A(5)"


def test_very_large_errors_are_not_classified():
    r = cost323.classify(sample(0.0, 40.0, 50), "gross")
    assert r.cls == cost323.NOT_CLASSIFIED and math.isnan(r.delta)
    assert r.delta_min > 30


def test_level_of_confidence_at_delta_min_is_pi0():
    e = sample(1.0, 3.0, 40, seed=3)
    r = cost323.classify(e, "group", "RI", "II")
    assert cost323.confidence_level(r.delta_min, r.mean, r.std, r.n) == pytest.approx(r.pi0, abs=1e-9)
    assert r.delta >= r.delta_min


def test_worst_class_is_the_system_class():
    assert cost323.worst_class(["A(5)", "C(15)", "B+(7)"]) == "C(15)"
    assert cost323.worst_class(["B(10)", cost323.NOT_CLASSIFIED]) == cost323.NOT_CLASSIFIED


@pytest.mark.parametrize("call, field", [
    (lambda: cost323.pi0(10, "R3", "I"), "test_conditions"),
    (lambda: cost323.pi0(10, "RII", "IV"), "environment"),
    (lambda: cost323.pi0(1), "sample size"),
    (lambda: cost323.classify([1.0], "gross"), "at least 2"),
    (lambda: cost323.classify([1.0, 2.0], "tandem"), "criterion"),
])
def test_bad_input_names_the_field(call, field):
    with pytest.raises(ValueError, match=field):
        call()
