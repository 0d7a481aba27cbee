"""Ranking figures checked against independent computations (SciPy, brute force) and known cases."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy import stats

from selector.errors import ConfigError
from selector.ranking import (
    apgr,
    ause,
    headroom_recovered,
    offload_curve,
    rank_report,
    rankdata,
    sparsification,
    spearman,
    sweep_apgr,
)

HYP = settings(max_examples=60, deadline=None, database=None)
values = hnp.arrays(np.float64, st.integers(2, 40),
                    elements=st.floats(-5, 5, allow_nan=False).map(lambda v: round(v, 1)))


@HYP
@given(x=values)
def test_rankdata_and_spearman_match_scipy(x):
    np.testing.assert_allclose(rankdata(x), stats.rankdata(x))
    y = np.cos(x) + 0.1 * np.arange(x.size)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", stats.ConstantInputWarning)  # a constant x: SciPy says nan, we say 0
        expected = stats.spearmanr(x, y).statistic
    got = spearman(x, y)
    if np.isnan(expected):
        assert got == 0.0
    else:
        assert got == pytest.approx(expected, abs=1e-12)


def test_offload_curve_by_hand():
    gain = np.array([1.0, 4.0, 0.0, 5.0])
    share, pgr = offload_curve(np.array([0.2, 0.9, 0.1, 0.5]), gain)  # order: 4.0, 5.0, 1.0, 0.0
    np.testing.assert_allclose(share, [0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(pgr, [0, 0.4, 0.9, 1.0, 1.0])
    # trapezoids: 0.25 * (0.2 + 0.65 + 0.95 + 1.0)
    assert apgr(np.array([0.2, 0.9, 0.1, 0.5]), gain) == pytest.approx(0.7)


def test_the_ideal_order_bounds_every_score_and_random_sits_at_a_half():
    rng = np.random.default_rng(0)
    gain = rng.exponential(size=20_000) ** 2
    ideal = apgr(gain, gain)
    assert ideal > 0.8
    assert abs(apgr(rng.random(gain.size), gain) - 0.5) < 0.01
    noisy = np.log(gain) + rng.normal(0, 1, gain.size)
    assert 0.5 < apgr(noisy, gain) < ideal
    assert headroom_recovered(gain, gain) == pytest.approx(1.0)
    assert 0 < headroom_recovered(noisy, gain) < 1
    # a constant score is the random order (ties broken at random), not the input order
    assert abs(apgr(np.zeros(gain.size), np.sort(gain)[::-1]) - 0.5) < 0.01


def test_sparsification_and_ause():
    gain = np.array([4.0, 3.0, 2.0, 1.0])
    x, y = sparsification(gain, gain, points=4)
    np.testing.assert_allclose(x, [0, 0.25, 0.5, 0.75])
    # kept after removing the top 0, 1, 2, 3: means 2.5, 2, 1.5, 1 over the mean 2.5
    np.testing.assert_allclose(y, [1.0, 0.8, 0.6, 0.4])
    assert ause(gain, gain, points=4) == 0.0
    # the reverse order keeps the largest: 2.5, 3, 3.5, 4 over 2.5 -> 1, 1.2, 1.4, 1.6; area (0 + .4 + .8 + 1.2) / 4
    assert ause(-gain, gain, points=4) == pytest.approx(0.6)


def test_rank_report_and_bad_input():
    r = rank_report("s", [1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    assert r.spearman == pytest.approx(1.0) and r.headroom_recovered == pytest.approx(1.0) and r.ause == 0.0
    with pytest.raises(ConfigError, match="3 scores for 2 gains"):
        apgr([1, 2, 3], [1, 2])
    with pytest.raises(ConfigError, match="finite"):
        spearman([1, np.nan], [1, 2])
    with pytest.raises(ConfigError, match="no gap"):
        offload_curve([1, 2], [0, 0])


def test_sweep_apgr():
    assert sweep_apgr([(0.5, 0.5)], 1.0, 0.0)["apgr"] == 0.5
    assert sweep_apgr([(0.2, 0.2)], 1.0, 0.0)["apgr"] == pytest.approx(0.8)
    assert sweep_apgr([], 1.0, 0.0)["apgr"] == 0.5
    assert sweep_apgr([(0.5, 0.5)], 0.3, 0.3)["apgr"] is None
