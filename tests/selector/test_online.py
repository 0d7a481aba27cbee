"""The online gap table and the drift alarm: they learn what the traffic says, forget at the rate they are
told, stay monotone, survive a restart, and alarm as often as CUSUM theory says."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from selector import GapTable
from selector.errors import CalibrationError, ConfigError
from selector.online import CusumDetector, OnlineGap, OnlineGapTable

PRIOR = GapTable("score:gap_head", cuts=(-6.0, -5.0, -4.0), values=(0.001, 0.002, 0.004, 0.008),
                 counts=(100, 100, 100, 100), method="isotonic", source="fast@sha256:abc")
CENTERS = (-7.0, -5.5, -4.5, -3.0)  # one score inside each row


def test_the_table_learns_a_drift_and_then_forgets_it_at_its_half_life():
    rng = np.random.default_rng(0)
    t = OnlineGapTable(PRIOR, half_life=400, prior_weight=20)
    after = (0.012, 0.012, 0.015, 0.03)  # a new condition: every row's gap is larger
    for _ in range(3000):
        k = int(rng.integers(0, 4))
        t.update(CENTERS[k], rng.exponential(after[k]))
    learned = t.refit().values
    np.testing.assert_allclose(learned, after, rtol=0.2)
    assert t.version == 1 and t.updates == 3000
    # back to the shipped condition: after a few half-lives the old evidence is gone
    for _ in range(3000):
        k = int(rng.integers(0, 4))
        t.update(CENTERS[k], rng.exponential(PRIOR.values[k]))
    np.testing.assert_allclose(t.refit().values, PRIOR.values, rtol=0.25)
    # the evidence of one sample halves over half_life updates elsewhere
    u = OnlineGapTable(PRIOR, half_life=100)
    u.update(-7.0, 0.01)
    for _ in range(100):
        u.update(-3.0, 0.01)
    assert u.evidence()[0] == pytest.approx(0.5, rel=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-9, 0), st.floats(0, 0.1), st.floats(0.1, 20)), min_size=1, max_size=60),
       st.sampled_from([True, False]))
def test_a_refit_is_monotone_in_the_priors_direction_and_keeps_its_rows(samples, increasing):
    prior = GapTable(PRIOR.feature, PRIOR.cuts, PRIOR.values if increasing else PRIOR.values[::-1], PRIOR.counts,
                     "isotonic", increasing=increasing)
    t = OnlineGapTable(prior, half_life=50)
    for f, g, w in samples:
        t.update(f, g, w)
    v = np.asarray(t.refit().values)
    assert t.table.cuts == prior.cuts
    assert (np.diff(v) >= -1e-15).all() if increasing else (np.diff(v) <= 1e-15).all()
    lo, hi = min(0.0, *prior.values), max(0.1, *prior.values)
    assert (v >= lo - 1e-12).all() and (v <= hi + 1e-12).all()  # means of the data and the prior


def test_importance_weights_undo_the_bias_of_a_cut_inside_a_row():
    """Within one row the gap grows with the score; the policy offloads scores above a cut in the row, and
    explores below it with probability p: weighted by 1/p the row's mean is the true one, unweighted not."""
    rng = np.random.default_rng(1)
    one = GapTable("score:s", cuts=(), values=(0.005,), counts=(100,), method="isotonic")
    weighted = OnlineGapTable(one, half_life=1e9, prior_weight=1e-6)
    unweighted = OnlineGapTable(one, half_life=1e9, prior_weight=1e-6)
    score = rng.uniform(0, 1, 200_000)
    gap = 0.002 + 0.01 * score  # true row mean 0.007
    p = 0.05
    for s_, g in zip(score.tolist(), gap.tolist(), strict=True):
        if s_ > 0.7:
            weighted.update(s_, g, 1.0)
            unweighted.update(s_, g, 1.0)
        elif rng.random() < p:
            weighted.update(s_, g, 1 / p)
            unweighted.update(s_, g, 1.0)
    assert weighted.refit().values[0] == pytest.approx(0.007, rel=0.02)
    assert unweighted.refit().values[0] > 0.0095  # dominated by the offloaded, high-score frames


def test_the_estimator_reads_the_current_version_and_decisions_can_say_which(tmp_path):
    t = OnlineGapTable(PRIOR, half_life=1e9, prior_weight=1)
    est = OnlineGap(t)
    before = est.estimate([0.1, 0.1], {"gap_head": -7.0})
    for _ in range(50):
        t.update(-7.0, 0.02)
    assert est.estimate([0.1, 0.1], {"gap_head": -7.0}) == before  # not until a refit
    t.refit()
    assert est.estimate([0.1, 0.1], {"gap_head": -7.0}) > 10 * before
    assert est.version == 1 and est.to_dict()["version"] == 1
    assert est.score([0.1, 0.1], {"gap_head": -7.0}) == ("score:gap_head", -7.0)
    t.reset()
    assert t.table is PRIOR and t.version == 2


def test_the_learned_table_survives_a_restart_and_a_bad_file_is_refused(tmp_path):
    rng = np.random.default_rng(2)
    t = OnlineGapTable(PRIOR, half_life=300)
    for _ in range(500):
        t.update(float(rng.uniform(-8, -2)), float(rng.exponential(0.01)))
    t.refit()
    path = t.save(tmp_path / "state" / "online_table.json")
    assert [p.name for p in path.parent.iterdir()] == ["online_table.json"]  # no temporary file left
    back = OnlineGapTable.load(path, PRIOR)
    assert back.table.values == t.table.values and back.version == t.version and back.updates == 500
    np.testing.assert_allclose(back.evidence(), t.evidence(), rtol=1e-12)

    other = GapTable(PRIOR.feature, (-6.0, -5.0), PRIOR.values[:3], PRIOR.counts[:3], "isotonic",
                     source=PRIOR.source)
    with pytest.raises(CalibrationError, match="another table"):
        OnlineGapTable.load(path, other)
    data = json.loads(path.read_text())
    for bad in ("{not json", json.dumps({**data, "schema": "x"}), json.dumps({**data, "weights": [1.0]}),
                json.dumps({**data, "sums": [-1.0, 0, 0, 0]})):
        path.write_text(bad)
        with pytest.raises(CalibrationError, match="online_table.json"):
            OnlineGapTable.load(path, PRIOR)
    with pytest.raises(CalibrationError):
        OnlineGapTable.load(tmp_path / "missing.json", PRIOR)


@pytest.mark.parametrize("sample", [(math.nan, 0.1, 1.0), (0.0, -0.1, 1.0), (0.0, 0.1, 0.0), (0.0, math.inf, 1.0)])
def test_bad_samples_and_settings_are_refused(sample):
    t = OnlineGapTable(PRIOR)
    with pytest.raises(ConfigError):
        t.update(*sample)
    with pytest.raises(ConfigError):
        OnlineGapTable(PRIOR, half_life=0)


def _siegmund_arl(k: float, h: float, delta: float) -> float:
    """Siegmund's approximation of a one-sided CUSUM's average run length under a mean shift ``delta``."""
    d, b = delta - k, h + 1.166
    if abs(d) < 1e-12:
        return b * b
    return (math.exp(-2 * d * b) + 2 * d * b - 1) / (2 * d * d)


def test_the_alarm_rate_and_delay_are_those_cusum_theory_gives():
    rng = np.random.default_rng(3)
    k, h = 0.5, 4.0  # a low threshold, so that false alarms are frequent enough to count
    runs, n = 300, 400
    fired = 0
    ref = rng.standard_normal(50_000)  # its empirical distribution is the standard normal's
    for _ in range(runs):
        d = CusumDetector(k=k, h=h, reference=ref)
        fired += any(d.update(z) for z in rng.standard_normal(n).tolist())
    arl_two_sided = 1 / (2 / _siegmund_arl(k, h, 0.0))
    expected = 1 - math.exp(-n / arl_two_sided)  # alarms as a renewal process with that mean
    assert abs(fired / runs - expected) < 0.1, (fired / runs, expected)
    delays = []
    for _ in range(200):
        d = CusumDetector(h=8.0, reference=ref)
        for i, z in enumerate((rng.standard_normal(200) + 1.0).tolist(), start=1):
            if d.update(z):
                delays.append(i)
                break
    assert abs(np.mean(delays) - _siegmund_arl(0.5, 8.0, 1.0)) < 2.5 and d.alarm["direction"] == "up"


def test_heavy_tailed_gaps_raise_no_more_false_alarms_than_normal_ones():
    """Squared errors are heavy-tailed: their log has a long lower tail. Standardized through the reference's
    empirical distribution they alarm as often as normal residuals do; by mean and sd, about twice as often."""
    rng = np.random.default_rng(5)
    runs, n, h = 300, 1000, 8.0

    def rate(reference, stream):
        fired = 0
        for _ in range(runs):
            d = CusumDetector(h=h, reference=reference)
            fired += any(d.update(x) for x in stream().tolist())
        return fired / runs

    log_exp = np.log(rng.exponential(1.0, 50_000))
    normal = rate(rng.standard_normal(50_000), lambda: rng.standard_normal(n))
    heavy = rate(log_exp, lambda: np.log(rng.exponential(1.0, n)))
    naive = rate(rng.normal(log_exp.mean(), log_exp.std(), 50_000), lambda: np.log(rng.exponential(1.0, n)))
    assert abs(heavy - normal) < 0.06 and naive > 1.5 * heavy, (normal, heavy, naive)


def test_the_reference_is_taken_from_the_warmup_and_the_log_ratio_residual_is_scale_free():
    rng = np.random.default_rng(4)
    d = CusumDetector(warmup=300)
    for g in rng.lognormal(np.log(0.003), 0.8, 300).tolist():
        assert not d.observe(g, 0.003)
    assert d.reference_size == 300 and abs(d.to_dict()["reference_median"]) < 0.15
    fired = [d.observe(g, 0.003, now=1000.0 + i) for i, g in enumerate(rng.lognormal(np.log(0.03), 0.8, 200))]
    assert any(fired) and d.alarm["time"] >= 1000.0 and d.alarm["index"] > 300
    assert d.to_dict()["alarm"] == d.alarm
    d.reset()
    assert d.alarm is None and d.s_hi == 0.0
    with pytest.raises(ConfigError):
        CusumDetector(h=0)


def test_the_alarm_dates_the_change_at_the_last_zero_of_its_statistic():
    rng = np.random.default_rng(5)
    d = CusumDetector(reference=rng.standard_normal(20_000))
    fired = [d.update(x) for x in np.r_[rng.standard_normal(1000), rng.normal(2.0, 1.0, 200)]]
    assert fired.count(True) == 1
    a = d.alarm
    assert a is not None and a["direction"] == "up" and 1000 < a["index"] < 1030
    assert abs(a["onset"] - 1000) <= 6 and a["since_onset"] == a["index"] - a["onset"]
    d.reset()
    d.update(5.0)
    d.update(5.0)
    assert d.alarm is None and d.to_dict()["s_up"] > 0  # the onset of a second change starts at the reset


def test_reanchoring_keeps_the_samples_since_the_change_and_raises_no_row_below_what_they_showed(tmp_path):
    t = OnlineGapTable(PRIOR, half_life=1e9, prior_weight=30)
    for _ in range(500):  # the old condition, every row
        for c, v in zip(CENTERS, PRIOR.values, strict=True):
            t.update(c, v)
    for _ in range(40):  # after the change: only the top row is seen, and its gaps are ten times larger
        t.update(CENTERS[3], 0.08)
    info = t.reanchor(40, weight=5.0)
    assert info["kept"] == 40 and info["level"] == pytest.approx(0.08)
    np.testing.assert_allclose(t.evidence(), [0, 0, 0, 40])  # the old condition's evidence is gone
    v = t.refit().values
    assert min(v) == pytest.approx(0.08)  # the rows nothing has reached since fall back on the change's level
    for _ in range(200):  # a row that turns out cheap learns it from its own samples
        t.update(CENTERS[0], 0.001)
    assert t.refit().values[0] < 0.004
    # the anchor survives a restart; a reset forgets it
    back = OnlineGapTable.load(t.save(tmp_path / "online_table.json"), PRIOR)
    assert back.table.values == t.table.values and back.anchored == t.anchored
    data = json.loads((tmp_path / "online_table.json").read_text())
    (tmp_path / "bad.json").write_text(json.dumps({**data, "anchor": {**data["anchor"], "values": [1.0]}}))
    with pytest.raises(CalibrationError, match="anchor"):
        OnlineGapTable.load(tmp_path / "bad.json", PRIOR)
    t.reset()
    assert t.anchored is None and t.refit().values == PRIOR.values
    with pytest.raises(ConfigError):
        t.reanchor(-1)


def test_a_fitted_table_carries_its_residuals_and_the_alarm_needs_no_warmup_from_them():
    from selector import fit_gap_table
    from selector.estimators import log_ratio_residuals

    rng = np.random.default_rng(6)
    s = rng.uniform(-3, 3, 5000)
    mean = 1e-3 * np.exp(s / 2)
    table = fit_gap_table(s, rng.exponential(mean), feature="score:gap_head", n_bins=12, min_count=50)
    q = table.residual_quantiles
    assert q is not None and len(q) == 201 and list(q) == sorted(q)
    assert GapTable.from_dict(json.loads(json.dumps(table.to_dict()))) == table
    assert GapTable.from_dict({k: v for k, v in table.to_dict().items() if k != "residual_quantiles"}) \
        .residual_quantiles is None  # files written before the field still load
    # the median residual of exponential gaps against their mean is log(ln 2)
    assert float(np.median(q)) == pytest.approx(math.log(math.log(2)), abs=0.1)
    assert float(log_ratio_residuals(0.0, 0.0)) == 0.0
    # the quantiles standardize as the residuals they summarize do, tails included
    full = CusumDetector(reference=log_ratio_residuals(rng.exponential(1.0, 5000), 1.0))
    summary = CusumDetector(reference=np.quantile(np.asarray(full._ref), np.linspace(0, 1, 201)), reference_of=5000)
    for r in (-12.0, -3.0, -0.37, 0.0, 0.5, 1.5, 2.2, 40.0):
        assert summary.standardize(r) == pytest.approx(full.standardize(r), abs=0.06)
    d = CusumDetector(reference=q, reference_of=sum(table.counts), warmup=10_000)  # no warmup: the table's serves
    new_s = rng.uniform(-3, 3, 3000)
    calm = [d.observe(float(g), float(table.lookup(x)))
            for x, g in zip(new_s, rng.exponential(1e-3 * np.exp(new_s / 2)), strict=True)]
    assert not any(calm)
    drifted = [d.observe(float(table.lookup(0.0)) * 3 * float(rng.exponential()), float(table.lookup(0.0)))
               for _ in range(100)]
    assert any(drifted) and d.alarm is not None and d.alarm["since_onset"] < 40
    with pytest.raises(Exception, match="residual_quantiles"):
        GapTable(**{**table.__dict__, "residual_quantiles": (1.0, 0.0)})
    theorem1 = fit_gap_table(s, rng.normal(0, 1e-3, 5000), feature="score:gap_head", target="theorem1",
                             increasing=None)
    assert theorem1.residual_quantiles is None  # a gap that can be negative has no log ratio
