"""Reachability core: the sample count, the enclosure, bloating and eps calibration, intersection tests, and the
policy of Eq. offPolRS on constructed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from reach import BoxTube, IntervalMatrix, UncertainLinearSystem, example1, samples_for, statistical_reach
from reach.calibration import bloat_factor, calibrate_epsilon
from reach.policy import BloatedReachGap, TubeCodec, nav_loss, reach_policies
from reach.statistical import ReachModel, bayes_threshold, type_one_error_bound
from reach.unsafe import GridUnsafe, PolygonUnsafe
from selector import RewardWeights

# -- the number of samples ----------------------------------------------------------------------------------


@pytest.mark.parametrize("p, delta, k", [(0.9, 0.1, 21), (0.95, 0.05, 58), (0.99, 0.01, 458), (0.999, 0.001, 6904)])
def test_sample_counts_against_hand_values(p, delta, k):
    assert samples_for(p, delta) == k
    assert k == math.ceil(math.log(delta) / math.log(p)) - 1  # the closed form of the docstring


def _k_from_first_principles(p: float, delta: float) -> int:
    """K computed without reach.statistical: the posterior of a uniform prior after K successes in K trials is
    Beta(K + 1, 1) (scipy), Jeffreys' Bayes factor is the posterior odds of H0: q >= p over its prior odds, and
    the threshold T solves Zuliani et al.'s type I error bound pi1 / (pi1 + T pi0) = delta numerically."""
    from scipy.optimize import brentq
    from scipy.stats import beta

    pi0, pi1 = beta.sf(p, 1, 1), beta.cdf(p, 1, 1)  # prior P(H0), P(H1) of the uniform prior
    t = brentq(lambda T: pi1 / (pi1 + T * pi0) - delta, 1e-12, 1e15, xtol=1e-12, rtol=1e-14)

    def factor(k: int) -> float:
        return (beta.sf(p, k + 1, 1) / beta.cdf(p, k + 1, 1)) / (pi0 / pi1)

    k = 1
    while factor(k) < t * (1 - 1e-9):
        k += 1
    return k


@pytest.mark.parametrize("p, delta", [(0.9, 0.1), (0.95, 0.05), (0.95, 0.01), (0.99, 0.01), (0.99, 0.05),
                                      (0.999, 0.001), (0.8, 0.2), (0.97, 0.003)])
def test_the_count_matches_the_bayes_factor_test_computed_from_first_principles(p, delta):
    assert samples_for(p, delta) == _k_from_first_principles(p, delta)


@given(p=st.floats(0.5, 0.9999), delta=st.floats(1e-6, 0.5))
@settings(max_examples=200, deadline=None)
def test_the_count_is_where_the_posterior_of_h0_reaches_one_minus_delta(p, delta):
    k = samples_for(p, delta)
    # posterior P(q >= p | k successes) = 1 - p^(k+1), independently of the Bayes-factor code
    assert 1 - p ** (k + 1) >= 1 - delta - 1e-9
    assert k == 1 or 1 - p ** k < 1 - delta + 1e-9
    assert type_one_error_bound(p, bayes_threshold(p, delta)) == pytest.approx(delta)


def test_more_confidence_or_less_error_needs_more_samples():
    assert samples_for(0.99, 0.05) > samples_for(0.95, 0.05)
    assert samples_for(0.95, 0.01) > samples_for(0.95, 0.05)
    for bad in ((0.0, 0.1), (1.0, 0.1), (0.9, 0.0), (0.9, 1.0)):
        with pytest.raises(ValueError):
            samples_for(*bad)


# -- systems and the enclosure ------------------------------------------------------------------------------


def test_example1_propagates_as_matrix_products():
    sys = example1()
    mats = sys.sample(np.random.default_rng(0), 5)
    assert ((mats[:, 0, 1] >= -2) & (mats[:, 0, 1] <= 2)).all()
    np.testing.assert_array_equal(mats[:, 1], np.tile([4.0, 6.0], (5, 1)))
    x = sys.propagate(mats, [1.0, 1.0], steps=3)
    for k in range(5):
        np.testing.assert_allclose(x[k, 3], np.linalg.matrix_power(mats[k], 3) @ [1.0, 1.0])


def test_the_augmented_system_carries_the_controls():
    a = IntervalMatrix.exact([[1.0, 0.1], [0.0, 1.0]])
    b = IntervalMatrix.from_center([[0.0], [0.1]], [[0.0], [0.02]])
    sys = UncertainLinearSystem(a, b)
    assert sys.augmented().shape == (3, 3)
    mats = sys.sample(np.random.default_rng(1), 4)
    u = np.array([[1.0], [0.5], [-1.0]])
    x = sys.propagate(mats, [0.0, 0.0], u)
    for k in range(4):
        s = np.zeros(2)
        for t in range(3):
            s = mats[k, :2, :2] @ s + mats[k, :2, 2:] @ u[t]
        np.testing.assert_allclose(x[k, 3], s)


@pytest.mark.parametrize("with_control", [False, True])
def test_every_sampled_trajectory_lies_in_its_tube(with_control):
    rng = np.random.default_rng(2)
    if with_control:
        sys = UncertainLinearSystem(IntervalMatrix.from_center(np.eye(3) * 0.98, 0.03),
                                    IntervalMatrix.from_center(np.ones((3, 1)) * 0.1, 0.02))
        r = statistical_reach(sys, [1.0, -1.0, 0.5], samples=50, rng=rng, controls=np.ones((6, 1)), keep_states=True)
    else:
        r = statistical_reach(example1(), [1.0, 1.0], samples=50, rng=rng, steps=4, keep_states=True)
    assert r.states is not None and r.states.shape[0] == r.samples
    assert r.tube.contains_states(r.states).all()  # the enclosure holds every sample, candidate and tests
    assert r.rounds >= 1 and r.samples >= 2 * 50 and r.seconds > 0


def test_the_tube_covers_fresh_trajectories_as_the_confidence_asks():
    sys, rng = example1(), np.random.default_rng(3)
    model = ReachModel("fast", 0.9, 0.1)
    cover = []
    for _ in range(60):
        tube = model(sys, [1.0, 1.0], rng=rng, steps=3).tube
        fresh = sys.propagate(sys.sample(rng, 2000), [1.0, 1.0], steps=3)
        cover.append(((fresh >= tube.lo - 1e-12) & (fresh <= tube.hi + 1e-12)).all(axis=(1, 2)).mean())
    cover = np.array(cover)
    assert (cover < 0.9).mean() <= 0.1  # the type I error bound, on 60 tubes
    assert cover.mean() > 0.9


# -- bloating and calibration -------------------------------------------------------------------------------


def box(lo, hi) -> BoxTube:
    return BoxTube(np.atleast_2d(lo), np.atleast_2d(hi))


def test_bloating_scales_each_box_about_its_center():
    t = box([[0.0, 0.0], [1.0, 1.0]], [[2.0, 1.0], [1.0, 3.0]])
    b = t.bloat(1.5)
    np.testing.assert_allclose(b.center, t.center)
    np.testing.assert_allclose(b.radius, 1.5 * t.radius)
    assert b.contains(t).all() and not t.contains(b)[0]
    with pytest.raises(ValueError):
        t.bloat(0.0)


def test_bloat_factor_and_eps_on_constructed_sets():
    fast = box([[0.0, 0.0]], [[2.0, 2.0]])  # center (1, 1), half-width 1
    assert bloat_factor(fast, box([[0.5, 0.5]], [[1.5, 1.5]])) == 0.5  # already inside
    assert bloat_factor(fast, box([[-1.0, 0.0]], [[2.0, 2.0]])) == 2.0  # 2 from the center on x
    assert bloat_factor(box([[1.0, 0.0]], [[1.0, 2.0]]), box([[0.9, 0.0]], [[1.0, 2.0]])) == math.inf
    pairs = [(fast, box([[0.0, -0.5]], [[2.0, 2.0]])), (fast, box([[-0.2, 0.0]], [[2.6, 2.0]]))]
    cal = calibrate_epsilon([[p] for p in pairs])  # two runs of one step each
    assert cal.mu == pytest.approx(1.6) and cal.eps == pytest.approx(1 - 1 / 1.6)
    assert cal.exceed_probability_bound == pytest.approx(1 / 3)
    # the same two steps as one run: the same eps, but the guarantee counts one run, not two steps
    one = calibrate_epsilon([pairs])
    assert one.eps == cal.eps and (one.runs, one.steps) == (1, 2) and one.exceed_probability_bound == 0.5
    assert one.per_run_mu == [pytest.approx(1.6)] and cal.per_run_mu == [pytest.approx(1.5), pytest.approx(1.6)]
    with pytest.raises(ValueError, match="no steps"):
        calibrate_epsilon([pairs, []])
    mu = 1 / (1 - cal.eps)
    assert all(f.bloat(mu).contains(s).all() for f, s in pairs)  # Property 3 on the calibration set
    tighter = 1 / (1 - (cal.eps - 1e-3))
    assert not all(f.bloat(tighter).contains(s).all() for f, s in pairs)  # and it is the smallest
    assert calibrate_epsilon([[(fast, box([[0.5, 0.5]], [[1.5, 1.5]]))]]).eps == 0.0


def test_eps_from_real_fast_and_slow_tubes_holds_on_its_calibration_runs():
    sys, rng = example1(), np.random.default_rng(4)
    fast, slow = ReachModel("fast", 0.9, 0.1), ReachModel("slow", 0.99, 0.01)
    pairs = [(fast(sys, x0, rng=rng, steps=3).tube, slow(sys, x0, rng=rng, steps=3).tube)
             for x0 in rng.uniform(-1, 1, (10, 2))]
    cal = calibrate_epsilon([[p] for p in pairs])
    assert 0 < cal.eps < 1
    assert all(f.bloat(1 / (1 - cal.eps)).contains(s).all() for f, s in pairs)


# -- intersection tests -------------------------------------------------------------------------------------


SQUARE = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
L_SHAPE = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 1.0], [1.0, 1.0], [1.0, 4.0], [0.0, 4.0]])


@pytest.mark.parametrize("poly, lo, hi, expect", [
    (SQUARE, [0.5, 0.5], [1.0, 1.0], True),      # box inside the polygon
    (SQUARE, [-1.0, -1.0], [3.0, 3.0], True),    # polygon inside the box
    (SQUARE, [1.5, -1.0], [2.5, 0.5], True),     # overlapping a corner
    (SQUARE, [-1.0, 0.8], [3.0, 1.2], True),     # a thin box across, no vertex inside either
    (SQUARE, [2.1, 0.0], [3.0, 2.0], False),     # beside it
    (SQUARE, [2.0, 2.0], [3.0, 3.0], True),      # touching at a corner counts
    (L_SHAPE, [2.0, 2.0], [3.0, 3.0], False),    # in the notch of a non-convex polygon
    (L_SHAPE, [0.5, 2.0], [0.8, 3.0], True),     # in its arm
])
def test_polygon_box_intersection(poly, lo, hi, expect):
    assert PolygonUnsafe([poly]).intersects([lo], [hi]).tolist() == [expect]


def test_grid_intersection_and_the_outside():
    mask = np.zeros((10, 10), dtype=bool)
    mask[4, 6] = True  # the cell x in [6, 7), y in [4, 5)
    g = GridUnsafe(mask, resolution=1.0)
    lo = np.array([[6.5, 4.5], [0.0, 0.0], [5.0, 3.0], [7.2, 4.0], [-1.0, 2.0]])
    hi = np.array([[6.6, 4.6], [2.0, 2.0], [6.01, 4.01], [8.0, 5.0], [0.5, 3.0]])
    assert g.intersects(lo, hi).tolist() == [True, False, True, False, True]  # the last reaches off the map
    assert not GridUnsafe(mask, 1.0, outside_unsafe=False).intersects(lo[4:], hi[4:])[0]
    assert g.distance_to_unsafe(6.5, 0.5) == pytest.approx(4.0)


# -- the policy -------------------------------------------------------------------------------------------


def test_offpolrs_calls_the_slow_model_only_when_the_bloated_fast_set_meets_the_obstacle():
    unsafe = PolygonUnsafe([np.array([[10.0, -1.0], [12.0, -1.0], [12.0, 1.0], [10.0, 1.0]])])
    codec = TubeCodec(steps=2, dim=2)

    def tube(x_hi: float) -> BoxTube:
        return BoxTube(np.array([[0.0, -0.5], [0.0, -0.5]]), np.array([[1.0, 0.5], [x_hi, 0.5]]))

    far, near, hit = tube(4.0), tube(9.0), tube(10.5)  # far; only bloated by 1.25 it meets U; it meets U
    eps = 0.2  # mu = 1.25: near's last box [0, 9] -> [-1.125, 10.125]
    est = BloatedReachGap(eps, unsafe, codec)
    assert est.estimate(far.to_vector()) == 0.0
    assert est.estimate(near.to_vector()) == math.inf
    assert est.estimate(hit.to_vector()) == math.inf
    assert nav_loss(codec.rows([far, near, hit]), unsafe, codec).tolist() == [0.0, 0.0, math.inf]

    pols = reach_policies(eps, unsafe, codec)
    w = RewardWeights(alpha=0.7, beta=0.3)
    rows_fast = codec.rows([far, near, near, hit, far])
    rows_slow = codec.rows([far, tube(8.0), tube(10.2), hit, hit])  # the slow sets of the same five steps
    assert pols["selector"].actions(rows_fast, 0.05, w).tolist() == [0, 1, 1, 1, 0]
    # the oracle calls only where the call changes the verdict: a false alarm of the bloated fast set (step
    # 2), or an unsafe step that it would certify (step 5: Property 3 failed there; Eq. loss_nav alone would
    # price the certification 0 and the slow set's stop inf)
    assert pols["oracle"].actions(rows_fast, 0.05, w, y_slow=rows_slow).tolist() == [0, 1, 0, 0, 1]
    assert pols["fast"].actions(rows_fast, 0.05, w).tolist() == [0, 0, 0, 0, 0]
    assert pols["slow"].actions(rows_fast, 0.05, w).tolist() == [1, 1, 1, 1, 1]
    d = pols["selector"].decide(near.to_vector(), 0.05, w)
    assert d.model == "slow" and d.estimator == "rs_bloat"
    assert (d.score, d.score_value) == ("bloated_set_meets_unsafe", 1.0)
    assert pols["selector"].decide(far.to_vector(), 0.05, w).score_value == 0.0
    assert pols["selector"].decide(near.to_vector(), math.inf, w).model == "fast"  # slow tier unreachable
