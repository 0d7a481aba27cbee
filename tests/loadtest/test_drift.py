"""The drift replay on a drift whose answer is known: after the switch a low score means a large gap. The
static selector never learns it, the online one catches up with a freshly calibrated one, the alarm fires
after the switch and not on stationary streams."""

from __future__ import annotations

import numpy as np
import pytest

from loadtest.drift import Pairs, describe, replay, within


def _pairs(rng, n, *, drifted):
    score = rng.normal(0.0, 1.0, n)
    # day: the gap grows with the score; after the switch every gap is ten times larger and grows less
    mean = np.where(score > 0, 4e-4, 1e-4) if not drifted else np.where(score > 0, 3e-3, 2e-3)
    return Pairs(score, rng.exponential(mean))


@pytest.fixture(scope="module")
def result():
    rng = np.random.default_rng(0)
    return replay(_pairs(rng, 4000, drifted=False), _pairs(rng, 4000, drifted=True), _pairs(rng, 3000, drifted=False),
                  _pairs(rng, 3000, drifted=True), lam=0.015, c_fast=0.008, c_slow=0.032, explore=0.05,
                  half_life=500, refit_every=20, window=200, repeats=10, seed=1)


def test_online_learning_catches_up_with_a_fresh_calibration_and_static_does_not(result):
    m = result["post_switch_mean_reward"]
    assert m["fresh"] > m["static"] and m["online"] > m["static"]
    assert result["slow_share_post_switch"]["static"] < 0.6 < result["slow_share_post_switch"]["fresh"]
    assert result["online_within_5pct_after"] is not None and result["online_within_5pct_after"] < 1500
    last = result["windows"][-1]
    assert abs(last["online"] - last["fresh"]) <= 0.05 * abs(last["fresh"])
    assert abs(last["static"] - last["fresh"]) > 0.05 * abs(last["fresh"])


def test_the_alarm_fires_after_the_switch_and_not_on_stationary_streams(result):
    assert result["alarm_after"] is not None and 0 <= result["alarm_after"] < 500
    assert not result["alarm_before_switch"] and result["false_alarm_runs"] <= 1
    assert 0 < result["shadow_share"] <= 0.05  # bounded by its setting
    text = describe(result)
    assert "online within 5% of fresh" in text and "false alarms over 10" in text
    d = result["decision_time_us"]
    assert set(d) == {f"{w}_{t}_us" for w in ("lookup", "decision") for t in ("static", "online")}
    assert all(0 < v < 1e5 for v in d.values()) and "selector's own work per frame" in text


def test_within_finds_where_two_reward_streams_stay_together():
    a = np.r_[np.full(300, -2.0), np.full(300, -1.0)]
    b = np.full(600, -1.0)
    assert within(a, b, window=50) == 347  # the first trailing window with at most 2 of 50 frames at -2 (5%)
    assert within(np.full(100, -2.0), np.full(100, -1.0), window=50) is None
    assert within(np.full(100, -1.0), np.full(100, -2.0), window=50) == 49  # better than b is caught up


def test_reanchoring_on_the_alarm_catches_up_sooner_than_learning_through_exploration_alone():
    rng = np.random.default_rng(3)
    parts = (_pairs(rng, 4000, drifted=False), _pairs(rng, 4000, drifted=True), _pairs(rng, 3000, drifted=False),
             _pairs(rng, 3000, drifted=True))
    kw = dict(lam=0.015, c_fast=0.008, c_slow=0.032, explore=0.02, half_life=500, refit_every=20, window=200,
              repeats=4, seed=1)
    plain = replay(*parts, anchor_weight=None, **kw)
    anchored = replay(*parts, **kw)
    assert anchored["alarm_after"] == plain["alarm_after"] is not None  # the same alarm, acted on
    assert anchored["online_within_5pct_after"] is not None
    assert plain["online_within_5pct_after"] is None or \
        anchored["online_within_5pct_after"] < plain["online_within_5pct_after"]
    m, p = anchored["post_switch_mean_reward"], plain["post_switch_mean_reward"]
    assert m["online"] > p["online"]
    assert anchored["false_alarm_runs"] == plain["false_alarm_runs"] <= 1


def test_the_pairs_are_made_once_per_key_and_a_bad_cache_is_made_again(tmp_path):
    from loadtest.drift import cached_pairs

    made = []

    def make():
        made.append(1)
        return Pairs(np.arange(3.0), np.full(3, 0.5))

    path = tmp_path / "pairs.npz"
    a = cached_pairs(path, {"frames": 3}, make)
    b = cached_pairs(path, {"frames": 3}, make)
    assert len(made) == 1 and np.array_equal(a.score, b.score) and np.array_equal(a.gap, b.gap)
    cached_pairs(path, {"frames": 4}, make)  # another key: made again
    path.write_bytes(b"not an npz")
    cached_pairs(path, {"frames": 4}, make)
    assert len(made) == 3 and [p.name for p in tmp_path.iterdir()] == ["pairs.npz"]
