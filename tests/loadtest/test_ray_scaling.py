"""The Ray Serve scaling report: rounds merge into one figure per setting, and the load step's table and
plot say when the autoscaler reached its most replicas and came back to one."""

from __future__ import annotations

import pytest

from loadtest.ray_scaling import _merge, format_scaling, plot_autoscale


def _round(goodput, seconds, p50):
    return {"sent": int(goodput * seconds), "answered": int(goodput * seconds), "failed": 0, "refused": 0,
            "other_status": {}, "seconds": seconds, "goodput_rps": goodput, "latency_ms_p50": p50,
            "latency_ms_p99": 2 * p50}


def test_rounds_merge_into_goodput_over_the_summed_time():
    m = _merge([_round(40.0, 10.0, 100.0), _round(60.0, 10.0, 80.0)])
    assert m["goodput_rps"] == pytest.approx(50.0) and m["rounds"] == 2 and m["answered"] == 1000
    assert m["latency_ms_p50"] == pytest.approx(90.0) and m["goodput_rps_per_round"] == [40.0, 60.0]


def test_the_report_prints_the_ratio_and_the_autoscalers_reaction(tmp_path):
    one, two = _merge([_round(40.0, 10.0, 100.0)]), _merge([_round(70.0, 10.0, 60.0)])
    one["ratio_to_first"], two["ratio_to_first"] = 1.0, 1.75
    one |= {"replicas": 1, "pinned": True}
    two |= {"replicas": 2, "pinned": True}
    replicas = [{"t": t * 0.5, "running": 2 if 30 <= t < 90 else 1, "other": 1 if 24 <= t < 30 else 0}
                for t in range(120)]
    res = {"num_cpus": 2, "ray_start_s": 6.0, "concurrency": 8, "requests_per_step": 300, "frame_bytes": 156_000,
           "fixed": {"1 pinned": one, "2 pinned": two},
           "autoscale": {"step_at_s": 10.0, "step_end_s": 30.0, "step_concurrency": 8, "max_replicas": 2,
                         "target_ongoing": 2.0, "hey": {"answered": 900, "refused": 0, "other_status": {}},
                         "replicas": replicas, "answered_per_s": [0] * 10 + [40] * 20 + [0] * 30,
                         "scale_up_after_s": 5.0, "scale_down_after_s": 15.0}}
    text = format_scaling(res)
    assert "       2    yes" in text
    assert "1.75" in text and "at 2 replicas 5.0 s after the step, back to 1 15.0 s after it ended" in text
    png = plot_autoscale(res, tmp_path / "autoscale.png")
    assert png.stat().st_size > 10_000
