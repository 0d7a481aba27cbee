"""Loss-gap estimators: Eq. offPolLR, Eq. offPolDNN, the empirical table, and the output features."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from selector import (
    CalibrationError,
    ConfigError,
    DNNBound,
    EmpiricalGap,
    GapTable,
    LinearRegressionBound,
    LossGapEstimator,
    UnknownNameError,
    fit_gap_table,
    squared_l2,
)
from selector.features import compute_feature, feature_names

HYP = settings(max_examples=60, deadline=None, database=None)

# ---------------------------------------------------------------------------------------------- the bounds


def test_lr_bound_hand_computed():
    est = LinearRegressionBound(epsilon=0.1)
    # ||y||^2 = 1 + 4 = 5 ; 0.01 * 5 / 1.21
    assert est.estimate([1.0, 2.0]) == pytest.approx(0.05 / 1.21)
    assert isinstance(est.estimate([1.0, 2.0]), float)
    assert LinearRegressionBound(epsilon=0.5).estimate([3.0]) == pytest.approx(0.25 * 9 / 2.25)
    assert LinearRegressionBound(epsilon=0.0).estimate([5.0, 5.0]) == 0.0
    assert est.to_dict() == {"name": "lr_bound", "epsilon": 0.1}
    assert est.name == "lr_bound"


def test_dnn_bound_hand_computed():
    est = DNNBound(epsilon=0.2, delta=0.1, M=3.0)
    # 0.1 * 3 + 0.9 * 0.04 * 2 / 0.64
    assert est.estimate([1.0, 1.0]) == pytest.approx(0.3 + 0.9 * 0.08 / 0.64)
    assert DNNBound(epsilon=0.0, delta=0.25, M=4.0).estimate([7.0]) == pytest.approx(1.0)
    assert DNNBound(epsilon=0.5, delta=0.0, M=100.0).estimate([2.0]) == pytest.approx(0.25 * 4 / 0.25)
    assert DNNBound(epsilon=0.1, delta=1.0, M=2.0).estimate([9.0, 9.0]) == pytest.approx(2.0)
    assert est.to_dict() == {"name": "dnn_bound", "epsilon": 0.2, "delta": 0.1, "M": 3.0}


@pytest.mark.parametrize(
    "est",
    [LinearRegressionBound(0.1), DNNBound(0.1, 0.05, 2.0)],
    ids=["lr", "dnn"],
)
def test_bounds_vectorized_match_scalar(est):
    y = np.random.default_rng(0).normal(size=(64, 4))
    batch = est.estimate(y)
    assert batch.shape == (64,)
    np.testing.assert_allclose(batch, [est.estimate(row) for row in y], rtol=1e-12)
    assert isinstance(est, LossGapEstimator)


def test_bounds_depend_on_the_sq_norm_only():
    a, b = np.array([3.0, 4.0, 0.0]), np.array([0.0, 0.0, 5.0])
    for est in (LinearRegressionBound(0.3), DNNBound(0.3, 0.1, 1.0)):
        assert est.estimate(a) == pytest.approx(est.estimate(b))


@pytest.mark.parametrize("eps", [-0.1, math.nan, math.inf])
def test_lr_bound_rejects_bad_epsilon(eps):
    with pytest.raises(ConfigError):
        LinearRegressionBound(epsilon=eps)


@pytest.mark.parametrize(
    ("eps", "delta", "M"),
    [(1.0, 0.1, 1.0), (1.5, 0.1, 1.0), (-0.1, 0.1, 1.0), (math.nan, 0.1, 1.0), (0.1, -0.1, 1.0), (0.1, 1.1, 1.0),
     (0.1, math.nan, 1.0), (0.1, 0.1, -1.0), (0.1, 0.1, math.inf)],
)
def test_dnn_bound_rejects_bad_parameters(eps, delta, M):
    with pytest.raises(ConfigError):
        DNNBound(epsilon=eps, delta=delta, M=M)


positive_rows = hnp.arrays(
    np.float64, st.tuples(st.integers(1, 8), st.integers(1, 5)),
    elements=st.floats(min_value=1e-3, max_value=1e3),
)


@HYP
@given(y_slow=positive_rows, eps=st.floats(min_value=0.0, max_value=2.0), data=st.data())
def test_lr_bound_is_above_the_true_gap_under_coreset_lr(y_slow, eps, data):
    """Eq. coresetLR: y_fast in [y_slow, (1 + eps) y_slow]  =>  L(y_fast, y_slow) <= Eq. offPolLR."""
    t = data.draw(hnp.arrays(np.float64, y_slow.shape, elements=st.floats(0.0, 1.0)))
    y_fast = y_slow * (1.0 + eps * t)
    gap = squared_l2(y_fast, y_slow)
    bound = LinearRegressionBound(eps).estimate(y_fast)
    assert np.all(bound * (1 + 1e-9) + 1e-12 >= gap)


@HYP
@given(
    y_slow=positive_rows,
    eps=st.floats(min_value=0.0, max_value=0.95),
    delta=st.floats(min_value=0.0, max_value=1.0),
    data=st.data(),
)
def test_dnn_bound_is_above_the_true_gap_under_coreset_dnn(y_slow, eps, delta, data):
    """Eq. coresetDNN: y_fast in [(1-eps) y_slow, (1+eps) y_slow] => L <= eps^2 ||y_fast||^2 / (1-eps)^2 <= bound
    for any delta, when M is at least the in-relation bound (M bounds every loss)."""
    t = data.draw(hnp.arrays(np.float64, y_slow.shape, elements=st.floats(-1.0, 1.0)))
    y_fast = y_slow * (1.0 + eps * t)
    gap = squared_l2(y_fast, y_slow)
    in_relation = eps**2 * np.square(y_fast).sum(axis=-1) / (1 - eps) ** 2
    assert np.all(in_relation * (1 + 1e-9) + 1e-12 >= gap)
    M = float(in_relation.max())
    bound = DNNBound(eps, delta, M).estimate(y_fast)
    assert np.all(bound * (1 + 1e-9) + 1e-12 >= gap)


# ------------------------------------------------------------------------------------------------ features


def test_features_hand_computed():
    y = np.array([[3.0, -4.0], [1.0, 0.0]])
    np.testing.assert_allclose(compute_feature("sq_norm", y), [25.0, 1.0])
    np.testing.assert_allclose(compute_feature("norm", y), [5.0, 1.0])
    np.testing.assert_allclose(compute_feature("max_abs", y), [4.0, 1.0])
    np.testing.assert_allclose(compute_feature("l1", y), [7.0, 1.0])
    np.testing.assert_allclose(compute_feature("abs:1", y), [4.0, 0.0])
    np.testing.assert_allclose(compute_feature("abs:-1", y), [4.0, 0.0])
    assert float(compute_feature("sq_norm", [3.0, -4.0])) == 25.0
    assert float(compute_feature("sq_norm", 2.0)) == 4.0
    assert "abs:<k>" in feature_names() and "sq_norm" in feature_names()


@pytest.mark.parametrize("name", ["nope", "abs:", "abs:x", "abs:2", "abs:-3"])
def test_unknown_feature_names(name):
    with pytest.raises(UnknownNameError) as info:
        compute_feature(name, np.ones((3, 2)))
    assert name in str(info.value)
    assert isinstance(info.value, KeyError)


# ---------------------------------------------------------------------------------------------- gap table


def _table() -> GapTable:
    return GapTable("sq_norm", cuts=(1.0, 2.0), values=(0.1, 0.2, 0.4), counts=(10, 20, 30), method="binned")


def test_gap_table_lookup_at_cut_points():
    t = _table()
    # row k covers cuts[k-1] <= f < cuts[k]
    np.testing.assert_allclose(t.lookup([-5.0, 0.999, 1.0, 1.5, 2.0 - 1e-12, 2.0, 1e9]),
                               [0.1, 0.1, 0.2, 0.2, 0.2, 0.4, 0.4])
    assert t.lookup(1.0) == 0.2 and isinstance(t.lookup(1.0), float)


def test_gap_table_rows_and_render():
    t = _table()
    assert t.rows() == [(-math.inf, 1.0, 10, 0.1), (1.0, 2.0, 20, 0.2), (2.0, math.inf, 30, 0.4)]
    text = t.render()
    lines = text.splitlines()
    assert lines[0].startswith("E[L(y_fast, y_slow) | sq_norm]") and "60 samples" in lines[0]
    assert lines[1].split() == ["from", "to", "n", "mean", "gap"]
    assert lines[2].split() == ["-inf", "1", "10", "0.1"]
    assert lines[3].split() == ["1", "2", "20", "0.2"]
    assert lines[4].split() == ["2", "inf", "30", "0.4"]
    th = GapTable("norm", (), (0.5,), (7,), "isotonic", target="theorem1").render()
    assert "L_fast - L_slow | norm" in th


def test_gap_table_validation():
    with pytest.raises(CalibrationError, match="len\\(values\\)"):
        GapTable("sq_norm", (1.0,), (0.1,), (1,), "binned")
    with pytest.raises(CalibrationError, match="strictly increasing"):
        GapTable("sq_norm", (2.0, 1.0), (0.1, 0.2, 0.3), (1, 1, 1), "binned")
    with pytest.raises(CalibrationError, match="strictly increasing"):
        GapTable("sq_norm", (1.0, 1.0), (0.1, 0.2, 0.3), (1, 1, 1), "binned")
    with pytest.raises(CalibrationError, match="finite"):
        GapTable("sq_norm", (1.0,), (0.1, math.nan), (1, 1), "binned")
    with pytest.raises(CalibrationError, match="malformed gap table"):
        GapTable.from_dict({"feature": "sq_norm", "cuts": []})
    with pytest.raises(CalibrationError, match="malformed gap table"):
        GapTable.from_dict({**_table().to_dict(), "values": ["a", "b", "c"]})


def test_gap_table_with_center():
    t = GapTable("sq_norm", cuts=(1.0,), values=(0.1, 0.9), counts=(5, 5), method="isotonic", center=(1.0, 2.0))
    # the feature is ||y - c||^2
    np.testing.assert_allclose(t.features([[1.0, 2.0], [2.0, 2.0], [3.0, 2.0]]), [0.0, 1.0, 4.0])
    np.testing.assert_allclose(EmpiricalGap(t).estimate([[1.5, 2.0], [1.0, 3.0], [9.0, 9.0]]), [0.1, 0.9, 0.9])
    assert EmpiricalGap(t).estimate([1.0, 2.0]) == 0.1
    assert t.feature_label == "sq_norm(y - c)"
    lines = t.render().splitlines()
    assert "| sq_norm(y - c)]" in lines[0] and lines[1] == "c = [1, 2]"
    assert GapTable.from_dict(json.loads(json.dumps(t.to_dict()))) == t
    with pytest.raises(ConfigError, match="does not match"):
        t.features([1.0, 2.0, 3.0])
    with pytest.raises(CalibrationError, match="center must be finite"):
        GapTable("sq_norm", (), (0.1,), (5,), "isotonic", center=(math.nan,))
    fitted = fit_gap_table(np.linspace(0, 1, 40), np.linspace(0, 1, 40), center=np.array([0.5, 0.5]))
    assert fitted.center == (0.5, 0.5)


def test_gap_table_dict_round_trip():
    t = _table()
    back = GapTable.from_dict(json.loads(json.dumps(t.to_dict())))
    assert back == t


def test_empirical_gap_batch_and_single():
    t = GapTable("sq_norm", cuts=(1.0,), values=(0.001, 0.02), counts=(50, 50), method="binned")
    est = EmpiricalGap(t)
    np.testing.assert_allclose(est.estimate([[0.5, 0.5], [1.0, 1.0], [1.0, 0.0]]), [0.001, 0.02, 0.02])
    assert est.estimate([0.1, 0.1]) == 0.001 and isinstance(est.estimate([0.1, 0.1]), float)
    assert est.estimate([2.0, 0.0]) == 0.02
    assert est.name == "empirical" and est.to_dict() == {"name": "empirical", "table": t.to_dict()}
    assert isinstance(est, LossGapEstimator)
    by_coord = EmpiricalGap(GapTable("abs:0", (0.5,), (1.0, 2.0), (1, 1), "binned"))
    np.testing.assert_allclose(by_coord.estimate([[0.1, 9.0], [-0.7, 0.0]]), [1.0, 2.0])


# ------------------------------------------------------------------------------------------- fit_gap_table


def _monotone(values, increasing=True) -> bool:
    v = np.asarray(values)
    d = np.diff(v)
    return bool(np.all(d >= -1e-12) if increasing else np.all(d <= 1e-12))


def test_isotonic_recovers_a_known_step_function():
    x = np.linspace(0.0, 1.0, 400)
    g = np.where(x < 0.5, 0.1, 0.5)
    t = fit_gap_table(x, g, n_bins=8, min_count=20)
    assert t.method == "isotonic" and t.increasing is True
    assert t.values == pytest.approx((0.1, 0.5))
    assert t.counts == (200, 200)
    assert len(t.cuts) == 1 and x[199] < t.cuts[0] < x[200]
    assert t.cuts[0] == pytest.approx(0.5 * (x[199] + x[200]))
    np.testing.assert_allclose(t.lookup([0.0, 0.49, 0.51, 1.0]), [0.1, 0.1, 0.5, 0.5])


def test_isotonic_on_noisy_data_is_monotone_and_respects_sizes():
    rng = np.random.default_rng(2)
    x = rng.uniform(0, 4, size=3000)
    g = 0.01 * x**2 + rng.normal(0, 0.02, size=x.size)
    t = fit_gap_table(x, g, n_bins=10, min_count=50)
    assert _monotone(t.values)
    assert len(t.values) <= 10
    assert min(t.counts) >= 50 and sum(t.counts) == x.size
    # each row is the mean of its samples
    idx = np.searchsorted(np.asarray(t.cuts), x, side="right")
    for k, v in enumerate(t.values):
        assert v == pytest.approx(g[idx == k].mean())
        assert t.counts[k] == int((idx == k).sum())
    # a good fit: close to the true curve on the interior
    mid = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(t.lookup(mid), 0.01 * mid**2, atol=0.03)


def test_isotonic_decreasing():
    rng = np.random.default_rng(3)
    x = rng.uniform(0, 1, size=1000)
    g = 1.0 - x + rng.normal(0, 0.05, size=x.size)
    t = fit_gap_table(x, g, increasing=False, n_bins=6, min_count=30)
    assert t.increasing is False
    assert _monotone(t.values, increasing=False) and t.values[0] > t.values[-1]
    assert len(t.values) <= 6 and min(t.counts) >= 30
    auto = fit_gap_table(x, g, increasing=None, n_bins=6, min_count=30)
    assert auto.increasing is False and auto.values == t.values


def test_ties_in_the_feature_get_one_value():
    x = np.repeat([1.0, 2.0, 3.0, 4.0], 25)
    g = np.tile(np.linspace(0, 1, 25), 4) + np.repeat([0.0, 1.0, 2.0, 3.0], 25)
    for method in ("isotonic", "binned"):
        t = fit_gap_table(x, g, method=method, n_bins=8, min_count=10)
        pred = t.lookup(x)
        for v in (1.0, 2.0, 3.0, 4.0):
            assert np.unique(pred[x == v]).size == 1
    iso = fit_gap_table(x, g, n_bins=8, min_count=10)
    assert iso.counts == (25, 25, 25, 25)
    assert iso.values == pytest.approx((0.5, 1.5, 2.5, 3.5))


def test_binned_method():
    x = np.arange(100, dtype=float)
    g = x / 100.0
    t = fit_gap_table(x, g, method="binned", n_bins=4, min_count=10)
    assert t.method == "binned" and t.increasing is None
    assert len(t.values) == 4 and t.counts == (25, 25, 25, 25)
    assert t.cuts == pytest.approx((24.75, 49.5, 74.25))
    assert t.values == pytest.approx((0.12, 0.37, 0.62, 0.87))
    # no shape constraint: a decreasing relation gives decreasing rows
    t2 = fit_gap_table(x, -g, method="binned", n_bins=4, min_count=10)
    assert t2.values == pytest.approx((-0.12, -0.37, -0.62, -0.87))


def test_binned_merges_underfilled_bins():
    # 20 ties at 50 between two runs of distinct values: the raw quantile cuts are
    # 9.9 19.8 29.7 45.6 50 54 69.3 79.2 89.1, so the bin [45.6, 50) is empty and gets merged away.
    x = np.concatenate([np.arange(0.0, 40.0), np.full(20, 50.0), np.arange(60.0, 100.0)])
    t = fit_gap_table(x, x / 100.0, method="binned", n_bins=10, min_count=5)
    assert len(t.values) == 9 and len(t.cuts) == 8
    assert t.counts == (10, 10, 10, 10, 20, 10, 10, 10, 10)
    assert t.lookup(50.0) == pytest.approx(0.5)
    assert t.values[3] == pytest.approx(np.arange(30.0, 40.0).mean() / 100.0)
    assert 50.0 not in t.cuts and min(t.counts) >= 5
    # a larger min_count merges more rows, still covering every sample once
    t2 = fit_gap_table(x, x / 100.0, method="binned", n_bins=10, min_count=15)
    assert min(t2.counts) >= 15 and sum(t2.counts) == 100


def test_binned_with_heavy_ties_at_the_minimum():
    x = np.concatenate([np.zeros(90), np.arange(1.0, 11.0)])  # 90 ties at 0, then 10 distinct values
    g = np.concatenate([np.zeros(90), np.ones(10)])
    t = fit_gap_table(x, g, method="binned", n_bins=10, min_count=5)
    assert t.counts == (90, 10) and t.values == pytest.approx((0.0, 1.0))
    assert t.lookup(0.0) == 0.0 and t.lookup(5.0) == 1.0


def test_single_row_when_min_count_is_everything():
    x = np.linspace(0, 1, 50)
    t = fit_gap_table(x, x, min_count=50)
    assert t.cuts == () and t.counts == (50,) and t.values == pytest.approx((0.5,))


@pytest.mark.parametrize(
    ("x", "g", "match"),
    [
        ([], [], "no calibration samples"),
        ([1.0, 2.0], [1.0], "2 feature values but 1 gaps"),
        ([1.0, math.nan], [1.0, 2.0], "finite"),
        ([1.0, 2.0], [1.0, math.inf], "finite"),
        ([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], "fewer than min_count"),
    ],
)
def test_fit_gap_table_rejects_bad_input(x, g, match):
    with pytest.raises(CalibrationError, match=match):
        fit_gap_table(x, g, min_count=20)


def test_fit_gap_table_rejects_bad_config():
    x = np.linspace(0, 1, 50)
    with pytest.raises(ConfigError, match="method"):
        fit_gap_table(x, x, method="spline")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="n_bins"):
        fit_gap_table(x, x, n_bins=0)
    with pytest.raises(ConfigError, match="min_count"):
        fit_gap_table(x, x, min_count=0)


def test_binned_with_more_bins_than_samples():
    x = np.arange(20, dtype=float)
    t = fit_gap_table(x, x, method="binned", n_bins=100, min_count=1)
    assert min(t.counts) >= 1 and sum(t.counts) == 20


feature_gap = st.integers(min_value=1, max_value=120).flatmap(
    lambda n: st.tuples(
        hnp.arrays(np.float64, n, elements=st.floats(-100, 100, allow_subnormal=False)),
        hnp.arrays(np.float64, n, elements=st.floats(-100, 100, allow_subnormal=False)),
    )
)


@HYP
@given(
    xg=feature_gap,
    increasing=st.booleans(),
    n_bins=st.integers(1, 12),
    min_count=st.integers(1, 30),
)
def test_isotonic_fit_is_monotone_for_any_data(xg, increasing, n_bins, min_count):
    x, g = xg
    assume(x.size >= min_count)
    t = fit_gap_table(x, g, increasing=increasing, n_bins=n_bins, min_count=min_count)
    assert _monotone(t.values, increasing)
    assert len(t.values) <= n_bins
    assert min(t.counts) >= min_count and sum(t.counts) == x.size
    # the table's counts match where its cuts put the samples
    idx = np.searchsorted(np.asarray(t.cuts), x, side="right")
    assert tuple(np.bincount(idx, minlength=len(t.values)).tolist()) == t.counts
    # predictions are monotone in the feature, too
    order = np.argsort(x, kind="stable")
    assert _monotone(np.asarray(t.lookup(x[order])), increasing)


@HYP
@given(xg=feature_gap, n_bins=st.integers(1, 12), min_count=st.integers(1, 30))
def test_binned_fit_row_sizes_for_any_data(xg, n_bins, min_count):
    x, g = xg
    assume(x.size >= min_count and x.size >= n_bins)
    t = fit_gap_table(x, g, method="binned", n_bins=n_bins, min_count=min_count)
    assert len(t.values) <= n_bins
    assert min(t.counts) >= min_count and sum(t.counts) == x.size


finite = st.floats(-1e6, 1e6, allow_nan=False)


@HYP
@given(
    cuts=st.lists(finite, max_size=10, unique=True).map(sorted),
    data=st.data(),
    method=st.sampled_from(["isotonic", "binned"]),
    target=st.sampled_from(["lemma1", "theorem1"]),
    increasing=st.sampled_from([True, False, None]),
    center=st.none() | st.lists(finite, min_size=1, max_size=4).map(tuple),
)
def test_gap_table_json_round_trip(cuts, data, method, target, increasing, center):
    n = len(cuts) + 1
    values = data.draw(st.lists(finite, min_size=n, max_size=n))
    counts = data.draw(st.lists(st.integers(0, 10**6), min_size=n, max_size=n))
    t = GapTable("sq_norm", tuple(cuts), tuple(values), tuple(counts), method, target, increasing, center)
    text = json.dumps(t.to_dict(), allow_nan=False)
    assert GapTable.from_dict(json.loads(text)) == t


def _merge_reference(vals, wts, sizes, min_count, n_bins):
    """The quadratic merge loop the table used before: the specification the fast one must match."""
    vals, wts, sizes = list(vals), list(wts), list(sizes)

    def merge(i):
        wt = wts[i] + wts[i + 1]
        vals[i] = (vals[i] * wts[i] + vals[i + 1] * wts[i + 1]) / wt if wt > 0 else 0.0
        wts[i] = wt
        sizes[i] += sizes[i + 1]
        del vals[i + 1], wts[i + 1], sizes[i + 1]

    while len(vals) > 1:
        small = [i for i, w in enumerate(wts) if w < min_count]
        if small:
            i = small[0]
        elif len(vals) > n_bins:
            merge(int(np.argmin(np.abs(np.diff(vals)))))
            continue
        else:
            break
        if i == len(vals) - 1 or (i > 0 and abs(vals[i] - vals[i - 1]) <= abs(vals[i + 1] - vals[i])):
            i -= 1
        merge(i)
    return vals, wts, sizes


@HYP
@given(data=st.data(), min_count=st.integers(1, 30), n_bins=st.integers(1, 12))
def test_block_merging_matches_the_reference_loop(data, min_count, n_bins):
    from selector.estimators import _merge_blocks

    n = data.draw(st.integers(1, 60))
    vals = sorted(data.draw(st.lists(st.sampled_from([0.0, 0.1, 0.2, 0.5, 1.0, 3.0]), min_size=n, max_size=n)))
    wts = [float(w) for w in data.draw(st.lists(st.integers(1, 25), min_size=n, max_size=n))]
    sizes = [1] * n
    assert _merge_blocks(vals, wts, sizes, min_count, n_bins) == _merge_reference(vals, wts, sizes, min_count, n_bins)


def test_isotonic_fit_of_many_blocks_matches_the_reference():
    from selector.estimators import _merge_blocks, _pava

    rng = np.random.default_rng(3)
    x = np.sort(rng.random(20_000))
    g = x + rng.normal(0, 0.002, x.size)  # small noise: about 2,000 blocks
    vals, wts, sizes = _pava(g, np.ones_like(g))
    assert len(vals) > 1000  # many blocks: the case the quadratic loop was slow on
    assert _merge_blocks(vals, wts, sizes, 50, 16) == _merge_reference(vals, wts, sizes, 50, 16)
