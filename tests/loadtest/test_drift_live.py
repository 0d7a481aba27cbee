"""The live drift experiment's parts: the telemetry's shadow counts spread over frames, the figures of three
runs, and one real edge answering a short stream."""

from __future__ import annotations

import numpy as np
import pytest

from loadtest.drift_live import LiveStream, live_drift, spread


def test_spread_puts_each_reads_increment_on_the_frames_since_the_previous_read():
    out = spread([(9, 0), (19, 5), (29, 5), (34, 6)], 35)
    np.testing.assert_allclose(out[:10], 0.0)
    np.testing.assert_allclose(out[10:20], 0.5)
    np.testing.assert_allclose(out[20:30], 0.0)
    np.testing.assert_allclose(out[30:35], 0.2)
    assert out.sum() == pytest.approx(6.0)


def _run(name, y, act, *, c_slow=0.05, alarm=None, shadow=None):
    n = len(y)
    return {"name": name, "y": y, "act": act, "degraded": np.zeros(n, bool), "c_slow": np.full(n, c_slow),
            "c_fast": np.full(n, 0.01), "shadow": np.zeros(n) if shadow is None else shadow, "alarm_at": alarm,
            "seconds": 1.0}


def test_live_figures_score_each_answer_against_the_slow_model_with_one_pair_of_costs():
    n, s = 400, 200
    y_slow = np.zeros((n, 2))
    off = np.full((n, 2), 0.2)  # a fast answer 0.2 off on both outputs: a gap of 0.08
    never = np.zeros(n, bool)
    after = np.arange(n) >= s + 50  # the online edge starts offloading 50 frames after the switch
    runs = [_run("static", off, never), _run("online", np.where(after[:, None], 0.0, off), after, alarm=s + 20),
            _run("fresh", np.where((np.arange(n) >= s)[:, None], 0.0, off), np.arange(n) >= s)]
    res = live_drift(runs, LiveStream([b""] * n, y_slow, s), lam=0.1, window=50)
    assert res["c_fast_s"] == pytest.approx(0.01) and res["c_slow_s"] == pytest.approx(0.05)
    m = res["post_switch_mean_reward"]
    assert m["static"] == pytest.approx(-(0.08 + 0.1 * 0.01))
    assert m["fresh"] == pytest.approx(-0.1 * 0.06)
    assert m["static"] < m["online"] < m["fresh"]
    assert res["online_within_5pct_after"] == 99  # the first trailing window of 50 wholly after frame 50
    assert res["alarm_after"] == 20 and not res["alarm_before_switch"]
    assert [w["from"] for w in res["windows"]] == [0, 50, 100, 150]


@pytest.mark.model
def test_a_live_edge_answers_the_stream_and_reports_its_learning(tmp_path):
    from loadtest.drift_live import render_stream, run_edge
    from perception.models import ASSETS
    from perception.predictor import Predictor

    slow = Predictor.load("slow")
    stream = render_stream(slow, ("morning",), "night", 12)
    assert len(stream) == 24 and stream.switch == 12 and stream.y_slow.shape == (24, 2)
    run = run_edge("online", stream, calibration=ASSETS / "selector_calibration.json", online=True, lam=0.015,
                   explore=0.5, h=10.0, logs=tmp_path, poll_every=4)
    assert run["y"].shape == (24, 2) and np.all(np.abs(run["y"]) <= 1.0)
    # the cloud answered the frames the policy sent it: those answers are the slow model's own
    sent = run["act"] & ~run["degraded"]
    np.testing.assert_allclose(run["y"][sent], stream.y_slow[sent], atol=1e-5)
    assert np.isfinite(run["c_fast"]).all()
    assert run["shadow"].sum() >= 0 and run["alarm_at"] is None
