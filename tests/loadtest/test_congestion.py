"""The congestion experiment's verdicts, on figures made up to exercise each of them."""

from __future__ import annotations

import pytest

from loadtest.cli import main
from loadtest.experiments import congestion_checks, format_congestion


def _step(rate, sel_share, sel_c, sel_reward, *, refused=0, answered=100):
    def pol(share, c, reward, refused=0):
        return {"sent": answered + refused, "answered": answered, "degraded": 0, "slow_share": share,
                "mean_c_slow_ms": c, "mean_cost": 0.05, "mean_loss": 0.01, "mean_reward": reward,
                "latency_ms_p50": 20.0, "latency_ms_p99": 90.0, "refused": refused, "failed": 0,
                "other_status": 0, "shed": 0}

    return {"rate": rate, "requests": answered, "policies": {
        "fast": pol(0.0, None, -0.02), "slow": pol(1.0, 200.0, -0.03, refused),
        "selector:empirical": pol(sel_share, sel_c, sel_reward)}}


def _res(steps):
    return {"lam": 0.01, "bandwidth": "8mbit", "seconds": 15, "frames": {"frames": 64, "mean_bytes": 147e3},
            "steps": steps}


def test_a_selector_that_sheds_as_the_load_rises_passes_every_check():
    res = _res([_step(2, 0.5, 190.0, -0.015), _step(8, 0.505, 400.0, -0.016), _step(32, 0.1, 1500.0, -0.019)])
    ch = congestion_checks(res)
    sel = ch["selectors"]["selector:empirical"]
    # 50.5% after 50% is within two frames' share of noise at 100 answers: still "falls"
    assert sel["share_falls"] and sel["c_slow_rises"] and sel["reward_above_fast_at_every_rate"]
    assert ch["refused"] == 0 and ch["failed"] == 0
    text = format_congestion(res | {"checks": ch})
    assert "50% -> 50% -> 10% (falls as the load rises)" in text and "at every rate: yes" in text


def test_each_failure_is_named():
    res = _res([_step(2, 0.3, 190.0, -0.015), _step(8, 0.6, 180.0, -0.021, refused=3)])
    ch = congestion_checks(res)
    sel = ch["selectors"]["selector:empirical"]
    assert not sel["share_falls"] and not sel["c_slow_rises"] and not sel["reward_above_fast_at_every_rate"]
    assert ch["refused"] == 3
    text = format_congestion(res | {"checks": ch})
    assert "does NOT fall" in text and "does NOT rise" in text and "at every rate: NO" in text
    assert "refused (503) in all runs: 3" in text


@pytest.mark.parametrize(("args", "message"), [
    (["--rates", "8", "4"], "from light to heavy"),
    (["--policies", "slow,fast"], "keep fast and a selector"),
    (["--bandwidth", "fast"], "rate"),
])
def test_the_command_refuses_bad_arguments_before_it_builds_anything(args, message, capsys):
    assert main(["testbed", "congestion", *args]) == 2
    assert message in capsys.readouterr().err
