"""Calibration: epsilon for a delta (both coreset relations), M, the gap table, and the JSON file."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from selector import (
    Calibration,
    CalibrationError,
    ConfigError,
    DNNBound,
    EmpiricalGap,
    LinearRegressionBound,
    SchemaError,
    UnknownNameError,
    calibrate,
    fit_epsilon,
    per_sample_epsilon,
    physical_loss_bound,
    squared_l2,
)
from selector.calibration import CALIBRATION_FORMAT, SCHEMA_VERSION, check_pairs

N, M_DIM, N_BAD = 1000, 4, 50  # 95% of rows inside the relation with eps = 0.1, 5% far outside


def _constructed(relation: str, seed: int = 0):
    """y_slow ~ U[0.2, 1]; y_fast = y_slow * (1 + u), |u| <= 0.1 on 950 rows, one coordinate off by 30-50% on 50."""
    rng = np.random.default_rng(seed)
    y_slow = rng.uniform(0.2, 1.0, size=(N, M_DIM))
    lo = -0.1 if relation == "two_sided" else 0.0
    u = rng.uniform(lo, 0.1, size=(N, M_DIM))
    bad = rng.choice(N, size=N_BAD, replace=False)
    big = rng.uniform(0.3, 0.5, size=N_BAD)
    if relation == "two_sided":
        big *= rng.choice([-1.0, 1.0], size=N_BAD)
    u[bad, rng.integers(0, M_DIM, size=N_BAD)] = big
    return y_slow * (1.0 + u), y_slow, u, bad


# ---------------------------------------------------------------------------------------- per_sample_epsilon


def test_per_sample_epsilon_equals_the_constructed_relative_error():
    y_fast, y_slow, u, _ = _constructed("two_sided")
    np.testing.assert_allclose(per_sample_epsilon(y_fast, y_slow), np.abs(u).max(axis=1), rtol=1e-9, atol=1e-12)
    y_fast, y_slow, u, _ = _constructed("one_sided")
    np.testing.assert_allclose(per_sample_epsilon(y_fast, y_slow, "one_sided"), u.max(axis=1), rtol=1e-9,
                               atol=1e-12)


def test_per_sample_epsilon_hand_computed_with_zeros_and_signs():
    y_slow = np.array([[0.0, 1.0], [0.0, 1.0], [1.0, 2.0], [1.0, 2.0], [-1.0, 2.0], [0.0, 0.0]])
    y_fast = np.array([[0.0, 1.1], [0.1, 1.0], [0.9, 2.0], [1.1, 2.4], [-1.2, 2.0], [0.0, 0.0]])
    two = per_sample_epsilon(y_fast, y_slow, "two_sided")
    np.testing.assert_allclose(two, [0.1, math.inf, 0.1, 0.2, 0.2, 0.0])
    one = per_sample_epsilon(y_fast, y_slow, "one_sided")
    # row 2 has y_fast below y_slow: no eps works one-sided; row 4 is further from 0 on the negative side
    np.testing.assert_allclose(one, [0.1, math.inf, math.inf, 0.2, 0.2, 0.0])


def test_per_sample_epsilon_1d_means_one_output():
    np.testing.assert_allclose(per_sample_epsilon([1.1, 2.0, 0.5], [1.0, 2.0, 1.0]), [0.1, 0.0, 0.5])


def test_per_sample_epsilon_unknown_relation():
    with pytest.raises(ConfigError, match="relation must be"):
        per_sample_epsilon([1.0], [1.0], "sideways")  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------------ fit_epsilon


def test_fit_epsilon_ranks_hand_computed():
    y_slow = np.ones(10)
    y_fast = 1.0 + np.arange(1, 11) / 100.0  # per-sample eps 0.01 .. 0.10
    emp = dict(finite_sample=False)  # the empirical quantile: ceil((1 - delta) n)
    assert fit_epsilon(y_fast, y_slow, 0.0, **emp) == pytest.approx(0.10)
    assert fit_epsilon(y_fast, y_slow, 0.1, **emp) == pytest.approx(0.09)  # ceil(0.9 * 10) = 9th
    assert fit_epsilon(y_fast, y_slow, 0.25, **emp) == pytest.approx(0.08)  # ceil(7.5) = 8th
    assert fit_epsilon(y_fast, y_slow, 0.95, **emp) == pytest.approx(0.01)  # ceil(0.5) = 1st
    # the default is the conformal rank ceil((1 - delta)(n + 1)), the one with a guarantee
    assert fit_epsilon(y_fast, y_slow, 0.1) == pytest.approx(0.10)  # ceil(9.9) = 10th
    assert fit_epsilon(y_fast, y_slow, 0.5) == pytest.approx(0.06)  # ceil(5.5) = 6th
    assert fit_epsilon(y_fast, y_slow, 0.05) == math.inf  # ceil(10.45) = 11 > n
    assert fit_epsilon(y_fast, y_slow, 0.0) == math.inf  # no sample size guarantees probability 1


def test_the_default_epsilon_keeps_its_promise_on_fresh_pairs():
    # For exchangeable pairs, a fresh pair falls at or below the k-th smallest of n calibration epsilons with
    # probability k / (n + 1). At n = 10, delta = 0.25 the default rank is ceil(0.75 * 11) = 9 (coverage
    # 9/11 = 0.82 >= 0.75); the empirical quantile's rank ceil(0.75 * 10) = 8 covers only 8/11 = 0.73.
    rng = np.random.default_rng(0)
    delta, n, draws = 0.25, 10, 10_000
    eps = rng.exponential(size=(draws, n + 1))
    ones = np.ones(n)
    cover = {fs: np.mean([row[n] <= fit_epsilon(1.0 + row[:n], ones, delta, finite_sample=fs) for row in eps])
             for fs in (True, False)}
    assert cover[True] >= 1 - delta  # 0.818 expected, 7 standard errors above 0.75
    assert cover[True] == pytest.approx(9 / 11, abs=0.015)
    assert cover[False] == pytest.approx(8 / 11, abs=0.015) and cover[False] < 1 - delta


def test_fit_epsilon_plain_rank_tolerates_float_rounding():
    y_slow = np.ones(100)
    y_fast = 1.0 + np.arange(1, 101) / 1000.0  # per-sample eps 0.001 .. 0.100
    assert (1 - 0.41) * 100 > 59  # 59.00000000000001 in floating point
    assert fit_epsilon(y_fast, y_slow, 0.41, finite_sample=False) == pytest.approx(0.059)  # the 59th, not the 60th


@pytest.mark.parametrize("delta", [-0.01, 1.0, 1.5])
def test_fit_epsilon_rejects_bad_delta(delta):
    with pytest.raises(ConfigError, match="delta must lie in"):
        fit_epsilon([1.0, 1.0], [1.0, 1.0], delta)


def test_fit_epsilon_two_sided_on_constructed_data():
    y_fast, y_slow, u, bad = _constructed("two_sided")
    eps = fit_epsilon(y_fast, y_slow, 0.05, finite_sample=False)
    good = np.setdiff1d(np.arange(N), bad)
    assert eps == pytest.approx(np.abs(u[good]).max(), rel=1e-9)
    assert 0.09 < eps <= 0.1 + 1e-12
    # asking for 96% coverage must reach into the 5% of large errors
    assert fit_epsilon(y_fast, y_slow, 0.04, finite_sample=False) >= 0.3 - 1e-12
    # the finite-sample rank ceil(0.95 * 1001) = 951 is one past the good rows
    assert fit_epsilon(y_fast, y_slow, 0.05, finite_sample=True) >= 0.3 - 1e-12
    eps_sorted = np.sort(per_sample_epsilon(y_fast, y_slow))
    assert fit_epsilon(y_fast, y_slow, 0.06, finite_sample=True) == eps_sorted[941 - 1]  # ceil(0.94 * 1001)
    assert fit_epsilon(y_fast, y_slow, 0.06, finite_sample=False) == eps_sorted[940 - 1]  # ceil(0.94 * 1000)
    # the one-sided relation does not hold on errors of both signs
    assert fit_epsilon(y_fast, y_slow, 0.05, relation="one_sided", finite_sample=False) == math.inf


def test_fit_epsilon_one_sided_on_constructed_data():
    y_fast, y_slow, u, bad = _constructed("one_sided")
    good = np.setdiff1d(np.arange(N), bad)
    eps = fit_epsilon(y_fast, y_slow, 0.05, relation="one_sided", finite_sample=False)
    assert eps == pytest.approx(u[good].max(), rel=1e-9)
    assert 0.09 < eps <= 0.1 + 1e-12
    eps_all = fit_epsilon(y_fast, y_slow, 0.0, relation="one_sided", finite_sample=False)
    assert eps_all == pytest.approx(u.max(), rel=1e-9)
    # a one-sided fit is also a two-sided one, with the same eps
    assert fit_epsilon(y_fast, y_slow, 0.05, finite_sample=False) == pytest.approx(eps)
    # flip the bad rows below y_slow: they leave the one-sided relation entirely
    y_fast2 = y_fast.copy()
    y_fast2[bad] = y_slow[bad] * 0.95
    assert fit_epsilon(y_fast2, y_slow, 0.05, relation="one_sided", finite_sample=False) == pytest.approx(eps)
    assert fit_epsilon(y_fast2, y_slow, 0.04, relation="one_sided", finite_sample=False) == math.inf


def test_fit_epsilon_finite_sample_rank_is_exact():
    y_slow = np.ones(99)
    y_fast = 1.0 + np.arange(1, 100) / 1000.0  # per-sample eps 0.001 .. 0.099
    assert fit_epsilon(y_fast, y_slow, 0.41, finite_sample=True) == pytest.approx(0.059)


# --------------------------------------------------------------------------------------------------- calibrate


def test_calibrate_on_constructed_data():
    y_fast, y_slow, u, bad = _constructed("two_sided")
    cal = calibrate(y_fast, y_slow, delta=0.05)
    # the default rank ceil(0.95 * 1001) = 951 is the smallest of the 50 large errors (each bad row's eps is
    # its one large coordinate); the empirical rank 950 is the largest of the 950 small ones
    assert cal.epsilon == pytest.approx(np.abs(u[bad]).max(axis=1).min(), rel=1e-12)
    good = np.setdiff1d(np.arange(N), bad)
    assert calibrate(y_fast, y_slow, delta=0.05, finite_sample=False).epsilon == pytest.approx(np.abs(u[good]).max())
    assert cal.delta == 0.05 and cal.relation == "two_sided" and cal.finite_sample is True
    assert cal.n_samples == N and cal.output_dim == M_DIM
    assert cal.share_within_epsilon == pytest.approx(0.951)  # the 950 small errors and the smallest large one
    assert cal.M_source == "observed_max"
    assert cal.M == pytest.approx(squared_l2(y_fast, y_slow).max())
    assert cal.table is not None and cal.table.feature == "sq_norm" and cal.table.target == "lemma1"
    assert sum(cal.table.counts) == N and min(cal.table.counts) >= 20 and len(cal.table.values) <= 16
    assert all(b >= a - 1e-15 for a, b in zip(cal.table.values, cal.table.values[1:], strict=False))

    with pytest.raises(CalibrationError, match="one-sided relation of Eq. coresetLR holds on every input"):
        cal.estimator("lr_bound")  # a two-sided epsilon in Eq. offPolLR's eps^2/(1+eps)^2 is not a bound
    dnn = cal.estimator("dnn_bound")
    assert isinstance(dnn, DNNBound) and (dnn.epsilon, dnn.delta, dnn.M) == (cal.epsilon, 0.05, cal.M)
    emp = cal.estimator("empirical")
    assert isinstance(emp, EmpiricalGap) and emp.table == cal.table
    with pytest.raises(UnknownNameError, match="known: dnn_bound, empirical, lr_bound"):
        cal.estimator("magic")

    text = cal.summary()
    assert "95.10% of 1000 samples" in text and "observed max" in text and "two_sided" in text


def test_calibrate_finite_sample_and_one_sided():
    y_fast, y_slow, _, _ = _constructed("one_sided")
    cal = calibrate(y_fast, y_slow, delta=0.05, relation="one_sided", finite_sample=True)
    assert cal.finite_sample is True and cal.relation == "one_sided"
    assert cal.epsilon >= 0.3 - 1e-12  # rank 951 of 1000: one of the large errors
    assert cal.share_within_epsilon == pytest.approx(0.951)


def test_lr_bound_only_under_its_premise_and_then_it_bounds_every_gap():
    y_fast, y_slow, _, _ = _constructed("one_sided")
    cal = calibrate(y_fast, y_slow, delta=0.0, relation="one_sided", finite_sample=False)  # Property 1 by construction
    lr = cal.estimator("lr_bound")
    assert isinstance(lr, LinearRegressionBound) and lr.epsilon == cal.epsilon
    assert (squared_l2(y_fast, y_slow) <= lr.estimate(y_fast) + 1e-15).all()
    # a two-sided epsilon plugged into the same formula misses real gaps: what the refusal prevents
    yf2, ys2, _, _ = _constructed("two_sided")
    two = calibrate(yf2, ys2, delta=0.0, finite_sample=False)
    assert (squared_l2(yf2, ys2) > LinearRegressionBound(two.epsilon).estimate(yf2)).any()
    assert (squared_l2(yf2, ys2) <= two.estimator("dnn_bound").estimate(yf2) + 1e-15).all()
    for bad in (two, calibrate(y_fast, y_slow, delta=0.05, relation="one_sided")):
        with pytest.raises(CalibrationError, match="use dnn_bound"):
            bad.estimator("lr_bound")


def test_calibrate_with_physical_bound():
    y_fast, y_slow, _, _ = _constructed("two_sided")
    M = physical_loss_bound(np.zeros(M_DIM), np.full(M_DIM, 1.5))
    assert M == pytest.approx(4 * 1.5**2)
    cal = calibrate(y_fast, y_slow, delta=0.05, M=M)
    assert cal.M == M and cal.M_source == "physical"
    assert cal.M >= squared_l2(y_fast, y_slow).max()
    assert "physical" in cal.summary()
    with pytest.raises(ConfigError, match="M must be"):
        calibrate(y_fast, y_slow, M=-1.0)
    with pytest.raises(ConfigError, match="M must be"):
        calibrate(y_fast, y_slow, M=math.inf)


def test_physical_loss_bound():
    assert physical_loss_bound([0.0, -1.0], [1.0, 1.0]) == 1.0 + 4.0
    assert physical_loss_bound(0.0, 3.0) == 9.0
    for lo, hi in [([1.0], [0.0]), ([0.0], [math.inf]), ([0.0, 0.0], [1.0]), ([math.nan], [1.0])]:
        with pytest.raises(ConfigError, match="low <= high"):
            physical_loss_bound(lo, hi)


def test_calibrate_theorem1_table_needs_truth():
    rng = np.random.default_rng(4)
    y_true = rng.uniform(0.2, 1.0, size=(300, 2))
    y_slow = y_true + rng.normal(0, 0.01, size=y_true.shape)
    y_fast = y_true * (1 + rng.uniform(-0.2, 0.2, size=y_true.shape))
    cal = calibrate(y_fast, y_slow, y_true, table_target="theorem1", min_count=30)
    assert cal.table is not None and cal.table.target == "theorem1"
    assert sum(cal.table.counts) == 300
    with pytest.raises(CalibrationError, match="needs y_true"):
        calibrate(y_fast, y_slow, table_target="theorem1")
    with pytest.raises(ConfigError, match="table_target"):
        calibrate(y_fast, y_slow, table_target="lemma2")  # type: ignore[arg-type]


def test_calibrate_small_sample_caps_min_count_and_binned_method():
    rng = np.random.default_rng(5)
    y_slow = rng.uniform(0.2, 1.0, size=(8, 3))
    y_fast = y_slow * 1.05
    cal = calibrate(y_fast, y_slow, min_count=20)  # 8 < 20: the table becomes one row
    assert cal.table is not None and cal.table.counts == (8,)
    binned = calibrate(y_fast, y_slow, method="binned", n_bins=2, min_count=2, feature="l1")
    assert binned.table is not None and binned.table.method == "binned" and binned.table.feature == "l1"


def test_calibrate_center():
    y_fast, y_slow, _, _ = _constructed("two_sided")
    cal = calibrate(y_fast, y_slow, center="mean")
    assert cal.table is not None and cal.table.center == pytest.approx(tuple(y_fast.mean(axis=0)))
    vec = calibrate(y_fast, y_slow, center=np.full(M_DIM, 0.5))
    assert vec.table is not None and vec.table.center == (0.5,) * M_DIM
    with pytest.raises(ConfigError, match="center"):
        calibrate(y_fast, y_slow, center="median")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="center has 2 entries"):
        calibrate(y_fast, y_slow, center=[0.5, 0.5])


@pytest.mark.parametrize(
    ("y_fast", "y_slow", "match"),
    [
        (np.zeros((0, 4)), np.zeros((0, 4)), "y_fast is empty"),
        (np.zeros((3, 0)), np.zeros((3, 0)), "y_fast is empty"),
        ([[1.0, math.nan], [1.0, 1.0]], [[1.0, 1.0], [1.0, 1.0]], "y_fast has 1 row\\(s\\) with NaN or inf"),
        ([[1.0, 1.0], [1.0, 1.0]], [[math.inf, 1.0], [-math.inf, 1.0]], "y_slow has 2 row\\(s\\) with NaN or inf"),
        (np.ones((3, 2)), np.ones((3, 3)), "y_fast has shape \\(3, 2\\) but y_slow has shape \\(3, 3\\)"),
        (np.ones((4, 2)), np.ones((3, 2)), "shape"),
        (np.ones((2, 2, 2)), np.ones((2, 2, 2)), "must have shape \\(n, m\\), got \\(2, 2, 2\\)"),
        (5.0, 5.0, "must have shape \\(n, m\\)"),
        ([["a", "b"]], [[1.0, 1.0]], "y_fast is not numeric"),
    ],
)
def test_bad_calibration_data(y_fast, y_slow, match):
    with pytest.raises(CalibrationError, match=match):
        calibrate(y_fast, y_slow)
    with pytest.raises(CalibrationError, match=match):
        fit_epsilon(y_fast, y_slow, 0.05)


def test_check_pairs_validates_truth():
    yf, ys, yt = check_pairs([1.0, 2.0], [1.0, 2.0])
    assert yf.shape == (2, 1) and ys.shape == (2, 1) and yt is None
    with pytest.raises(CalibrationError, match="y_true has shape"):
        check_pairs(np.ones((3, 2)), np.ones((3, 2)), np.ones((3, 1)))
    with pytest.raises(CalibrationError, match="y_true has 1 row"):
        check_pairs(np.ones((3, 2)), np.ones((3, 2)), [[1.0, 1.0], [1.0, math.nan], [1.0, 1.0]])


# ------------------------------------------------------------------------------------------------------- files


def test_save_load_round_trip(tmp_path):
    y_fast, y_slow, _, _ = _constructed("two_sided")
    cal = calibrate(y_fast, y_slow, delta=0.05, metadata={"split": "calib", "seed": 0})
    path = cal.save(tmp_path / "sub" / "calibration.json")
    assert path.exists() and not (tmp_path / "sub" / "calibration.json.tmp").exists()
    data = json.loads(path.read_text())
    assert data["format"] == CALIBRATION_FORMAT and data["schema_version"] == SCHEMA_VERSION
    assert data["table"]["cuts"] == list(cal.table.cuts)
    back = Calibration.load(path)
    assert back == cal
    assert back.table == cal.table and back.metadata == {"split": "calib", "seed": 0}
    # the loaded calibration builds the same estimators
    assert back.estimator("empirical").estimate(y_fast[:5]).tolist() == cal.estimator("empirical").estimate(
        y_fast[:5]).tolist()


def test_infinite_epsilon_is_written_as_null(tmp_path):
    y_fast, y_slow, _, _ = _constructed("two_sided")
    cal = calibrate(y_fast, y_slow, relation="one_sided")
    assert cal.epsilon == math.inf
    text = cal.to_json()
    assert "Infinity" not in text and json.loads(text)["epsilon"] is None
    back = Calibration.load(cal.save(tmp_path / "c.json"))
    assert back.epsilon == math.inf and back == cal


def test_calibration_without_table_round_trips(tmp_path):
    cal = Calibration(epsilon=0.1, delta=0.05, M=2.0, M_source="physical", relation="two_sided",
                      n_samples=10, output_dim=2, share_within_epsilon=0.95)
    back = Calibration.load(cal.save(tmp_path / "c.json"))
    assert back == cal and back.table is None
    with pytest.raises(CalibrationError, match="no empirical table"):
        back.estimator("empirical")


def _write(tmp_path, data) -> str:
    p = tmp_path / "c.json"
    p.write_text(data if isinstance(data, str) else json.dumps(data))
    return str(p)


def test_load_rejects_other_formats_and_versions(tmp_path):
    good = Calibration(epsilon=0.1, delta=0.05, M=2.0, M_source="physical", relation="two_sided",
                       n_samples=10, output_dim=2, share_within_epsilon=0.95).to_dict()
    with pytest.raises(SchemaError, match="not a selector calibration"):
        Calibration.load(_write(tmp_path, {**good, "format": "something.else"}))
    with pytest.raises(SchemaError, match="not a selector calibration"):
        Calibration.load(_write(tmp_path, [1, 2, 3]))
    with pytest.raises(SchemaError, match="schema_version 3 is not supported"):
        Calibration.load(_write(tmp_path, {**good, "schema_version": 3}))
    # a version-1 file (before score-keyed tables) still loads
    old = {**good, "schema_version": 1}
    assert Calibration.load(_write(tmp_path, old)).epsilon == 0.1
    no_version = dict(good)
    del no_version["schema_version"]
    with pytest.raises(SchemaError, match="schema_version None"):
        Calibration.load(_write(tmp_path, no_version))
    missing = dict(good)
    del missing["delta"]
    with pytest.raises(CalibrationError, match="malformed calibration"):
        Calibration.load(_write(tmp_path, missing))
    with pytest.raises(CalibrationError, match="malformed"):
        Calibration.load(_write(tmp_path, {**good, "table": {"feature": "sq_norm"}}))


def test_load_corrupt_and_missing_files(tmp_path):
    with pytest.raises(CalibrationError, match="is not valid JSON") as info:
        Calibration.load(_write(tmp_path, '{"format": "edgecloud.selector.calibration", '))
    assert not isinstance(info.value, SchemaError)
    with pytest.raises(CalibrationError, match="calibration file not found"):
        Calibration.load(tmp_path / "nope.json")
