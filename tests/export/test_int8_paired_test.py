"""The int8 acceptance test (export/validate.py paired_r1_test): exact McNemar over the test
queries, fp32 and int8 top-1 right or wrong on the same queries, with its interval; export
refuses only a loss beyond noise and over the tolerance, in one line."""
import math

import numpy as np
import pytest

from proteus_edge.export.validate import binom_tail, paired_r1_test


def pairs(b: int, c: int, n: int, both_right: int = 0):
    """n queries: b right only in fp32, c only in int8, both_right in both, the rest in none."""
    fp32 = np.zeros(n, bool)
    int8 = np.zeros(n, bool)
    fp32[:b] = True
    int8[b:b + c] = True
    fp32[b + c:b + c + both_right] = int8[b + c:b + c + both_right] = True
    return fp32, int8


def test_one_flipped_query_of_thirty_is_noise():
    t = paired_r1_test(*pairs(1, 0, 30, both_right=20), tol_points=1.0)
    assert (t["n"], t["b_fp32_only"], t["c_int8_only"]) == (30, 1, 0)
    assert t["p_value"] == 0.5 and t["verdict"] == "accept"
    assert t["r1_change"] == pytest.approx(-100 / 30)
    assert (t["r1_fp32"], t["r1_int8"]) == pytest.approx((100 * 21 / 30, 100 * 20 / 30))
    # with one changed query the change is -1 or 0 queries; Clopper-Pearson on b/(b+c) = 1/1
    lo, hi = t["r1_change_interval"]
    assert lo == pytest.approx(-100 / 30)
    assert hi == pytest.approx(100 / 30 * (1 - 2 * 0.05), abs=1e-9)


def test_twelve_lost_of_two_hundred_is_refused():
    t = paired_r1_test(*pairs(12, 0, 200), tol_points=1.0)
    assert t["p_value"] == pytest.approx(2.0 ** -12) and t["verdict"] == "refuse"
    lo, hi = t["r1_change_interval"]
    # b = m = 12: the lower bound on b/m solves p**12 = alpha
    assert lo == pytest.approx(-6.0)
    assert hi == pytest.approx(100 * 12 / 200 * (1 - 2 * 0.05 ** (1 / 12)), abs=1e-9)
    assert hi < 0


def test_exact_p_values_by_hand():
    # b=5, c=1: P(X >= 5 | 6, 1/2) = (6 + 1) / 64; b=8, c=1: (9 + 1) / 512
    assert paired_r1_test(*pairs(5, 1, 40))["p_value"] == pytest.approx(7 / 64)
    t = paired_r1_test(*pairs(8, 1, 40), tol_points=1.0)
    assert t["p_value"] == pytest.approx(10 / 512) and t["verdict"] == "refuse"
    # int8 better: nothing to refuse, p near 1
    better = paired_r1_test(*pairs(2, 9, 40))
    assert better["p_value"] > 0.99 and better["verdict"] == "accept"
    assert better["r1_change"] == pytest.approx(100 * 7 / 40)
    none = paired_r1_test(*pairs(0, 0, 30, both_right=25))
    assert none["p_value"] == 1.0 and none["r1_change_interval"] == [0.0, 0.0]


def test_the_tolerance_keeps_a_real_but_small_loss():
    """2000 queries: 60 lost, 30 gained is beyond noise (p 0.001) but 1.5 points."""
    fp32, int8 = pairs(60, 30, 2000)
    assert paired_r1_test(fp32, int8, tol_points=1.0)["verdict"] == "refuse"
    assert paired_r1_test(fp32, int8, tol_points=2.0)["verdict"] == "accept"
    assert paired_r1_test(fp32, int8, alpha=0.0005, tol_points=1.0)["verdict"] == "accept"


@pytest.mark.parametrize("alpha", [0.05, 0.025])
def test_the_interval_is_below_zero_exactly_when_the_test_refuses(alpha):
    for b in range(0, 16):
        for c in range(0, 16):
            t = paired_r1_test(*pairs(b, c, 60), alpha=alpha)
            assert t["interval_level"] == pytest.approx(1 - 2 * alpha)
            lo, hi = t["r1_change_interval"]
            assert lo <= t["r1_change"] <= hi
            assert (t["verdict"] == "refuse") == (hi < 0) == (t["p_value"] < alpha), (b, c)


def test_binomial_tail_matches_the_sum_of_terms():
    for m in (1, 7, 30):
        for k in range(0, m + 2):
            for p in (0.1, 0.5, 0.83):
                exact = sum(math.comb(m, i) * p ** i * (1 - p) ** (m - i)
                            for i in range(k, m + 1))
                assert binom_tail(k, m, p) == pytest.approx(exact, rel=1e-9, abs=1e-300)
    # many discordant pairs: no overflow
    assert binom_tail(1500, 3000, 0.5) == pytest.approx(0.5, abs=0.01)
    t = paired_r1_test(*pairs(1600, 1400, 20000), tol_points=0.5)
    assert t["p_value"] < 0.001 and t["verdict"] == "refuse"


def test_other_query_sets_are_refused():
    with pytest.raises(ValueError, match="same queries"):
        paired_r1_test(np.ones(3, bool), np.ones(4, bool))


def test_export_refuses_in_one_line_and_accepts_one_flip(tmp_path):
    from proteus_edge.export.main import ExportConfig, ExportToleranceError, check_tolerance

    c = ExportConfig(models=tmp_path, data=tmp_path, out=tmp_path / "b")
    ok = {"tolerance": {"r1_test": paired_r1_test(*pairs(1, 0, 30), tol_points=c.tol_r1),
                        "stage2_mean_change_pct": 0.0}}
    check_tolerance(c, ok)
    assert "failed" not in ok
    bad = {"tolerance": {"r1_test": paired_r1_test(*pairs(12, 0, 200), tol_points=c.tol_r1),
                         "stage2_mean_change_pct": 0.0}}
    with pytest.raises(ExportToleranceError) as err:
        check_tolerance(c, bad)
    message = str(err.value)
    assert "\n" not in message and bad["failed"] and err.value.report is bad
    assert "R@1 by -6.0 points over 200 test queries (12 right only in fp32, 0 only in int8; " \
           "McNemar p 0.000244, 90 % interval -6.0..-3.3)" in message
    with pytest.raises(Exception, match="--r1-alpha 0.7"):
        ExportConfig(models=tmp_path, data=tmp_path, out=tmp_path, r1_alpha=0.7).check()
