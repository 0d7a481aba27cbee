"""``edgecloud-loadtest``: bad arguments, and a short real run against cloud and edge started locally."""

from __future__ import annotations

import csv
import json

import pytest

from loadtest.cli import main


@pytest.mark.parametrize("argv, message", [
    (["run", "--policies", "fast,bogus"], "unknown policy 'bogus'"),
    (["run", "--policies", "fast:empirical"], "only the selector takes an estimator"),
    (["run", "--policies", "selector:magic"], "the estimator must be"),
    (["run", "--policies", "selector:empirical"], "keep both in --policies"),
    (["run", "--sweep", "1e-3,-1"], "every lambda must be"),
    (["run", "--edge", "http://127.0.0.1:9"], "give --cloud and --token"),
    (["run", "--source", "/nonexistent/folder", "--sweep", "none"], "neither 'test', 'trajectory' nor a folder"),
    (["run", "--warmup", "-1"], "--warmup must be >= 0"),
    (["drift", "--costs-ms", "3"], "two positive numbers"),
    (["drift", "--costs-ms", "3,x"], "two positive numbers"),
    (["drift", "--costs-ms", "3,-40"], "two positive numbers"),
    (["drift", "--costs-ms", "3,40", "--live"], "live edges measure their own costs"),
    (["run", "--robot-token-file", "/nonexistent/tokens.txt"], "--robot-token-file /nonexistent/tokens.txt: cannot"),
])
def test_bad_arguments_exit_2_with_a_message(argv, message, capsys, monkeypatch):
    monkeypatch.delenv("EDGECLOUD_CLOUD_TOKEN", raising=False)
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_the_robot_token_file_gives_the_run_its_first_robot_token(tmp_path, monkeypatch, capsys):
    import os

    from loadtest.cli import ROBOT_TOKEN_ENV

    monkeypatch.setenv(ROBOT_TOKEN_ENV, "before")  # restored after the test, whatever main sets
    tokens = tmp_path / "robot-tokens.txt"
    tokens.write_text("robot7:tok-7\nrobot8:tok-8\n")
    # a run that stops at its first check, after the token is read
    assert main(["run", "--robot-token-file", str(tokens), "--warmup", "-1"]) == 2
    assert os.environ[ROBOT_TOKEN_ENV] == "tok-7" and "tok-7" not in capsys.readouterr().err
    tokens.write_text("robot7 tok-7\n")
    assert main(["run", "--robot-token-file", str(tokens)]) == 2
    assert "line 1: not 'id:token'" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["run", "--frames", "0"], ["run", "--rate", "inf"], ["throughput", "--rates", "-3"]])
def test_argparse_refuses_non_positive_numbers(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and "must be a finite number > 0" in capsys.readouterr().err


@pytest.mark.model
@pytest.mark.zenoh
def test_a_short_run_against_local_services_writes_the_report(tmp_path, capsys):
    out = tmp_path / "lt"
    rc = main(["run", "--frames", "6", "--sweep", "1e-3,100", "--warmup", "1", "--out", str(out), "--quiet"])
    printed = capsys.readouterr()
    assert rc == 0, printed.err
    rep = json.loads((out / "report.json").read_text())
    pol = rep["policies"]
    from perception.models import ASSETS
    from selector import Calibration

    # Eq. offPolDNN needs epsilon < 1: an edge whose calibration cannot serve it is run without it, and says so
    served = Calibration.load(ASSETS / "selector_calibration.json").epsilon < 1
    assert ("selector:dnn_bound left out: Eq. offPolDNN needs 0 <= epsilon < 1" in printed.err) is not served
    expected = {"fast", "slow", "random", "selector:empirical", "oracle"}
    if served:
        expected.add("selector:dnn_bound")
    assert set(pol) == expected
    assert all(p["failed"] == 0 and p["answered"] == 6 for p in pol.values())
    assert pol["fast"]["slow_share"] == 0.0 and pol["slow"]["slow_share"] == 1.0
    assert pol["slow"]["mean_gap_to_slow"] < 1e-9  # the edge's slow answers are the reference pass's
    assert pol["slow"]["mean_loss"] < pol["fast"]["mean_loss"]  # fp32 beats int8 on average, even on 6 frames
    assert pol["oracle"]["mean_reward"] >= max(pol[k]["mean_reward"] for k in ("fast", "slow")) - 1e-12
    assert pol["slow"]["mean_cost"] > pol["fast"]["mean_cost"] > 0
    assert [p["lam"] for p in rep["lambda_sweep"]["points"]] == [1e-3, 100.0]
    assert rep["lambda_sweep"]["points"][1]["slow_share"] == 0.0  # lambda 100: a cloud call is never worth it
    with (out / "requests.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6 * (len(pol) - 1 + 2) and {r["run"] for r in rows} >= {"fast", "selector:empirical@lam=100"}
    for name in ("cumulative_reward", "cost_vs_loss", "latency_cdf", "slow_share", "lambda_sweep"):
        assert (out / f"{name}.png").stat().st_size > 10_000
    assert "APGR selector" in printed.out and "vs best realizable baseline" in printed.out


@pytest.mark.model
@pytest.mark.zenoh
def test_the_zenoh_stream_mode_carries_the_per_frame_policy(tmp_path, capsys):
    out = tmp_path / "lt"
    rc = main(["run", "--transport", "zenoh", "--frames", "5", "--policies", "fast,slow", "--sweep", "none",
               "--warmup", "1", "--out", str(out), "--quiet", "--no-plots"])
    printed = capsys.readouterr()
    assert rc == 0, printed.err
    pol = json.loads((out / "report.json").read_text())["policies"]
    assert pol["fast"]["answered"] + pol["fast"]["dropped"] == 5 and pol["fast"]["failed"] == 0
    assert pol["fast"]["answered"] >= 1 and pol["slow"]["answered"] >= 1
    assert pol["fast"]["slow_share"] == 0.0 and pol["slow"]["slow_share"] == 1.0  # the header's policy applied


def test_runs_the_edge_cannot_serve_are_read_from_its_readyz(monkeypatch):
    import httpx

    from loadtest import live

    body = {"status": "ready", "estimators": {"empirical": {"available": True, "reason": None},
                                              "dnn_bound": {"available": False, "reason": "epsilon 1.17 >= 1"}}}
    seen = []

    def get(url, timeout):
        seen.append(url)
        return httpx.Response(200, json=body, request=httpx.Request("GET", url))

    monkeypatch.setattr(httpx, "get", get)
    runs = {"fast": {"policy": "fast"}, "selector:empirical": {"policy": "selector", "estimator": "empirical"},
            "selector:dnn_bound": {"policy": "selector", "estimator": "dnn_bound"}}
    assert live.unservable("https://edge:8000", runs) == {"selector:dnn_bound": "epsilon 1.17 >= 1"}
    assert seen == ["https://edge:8000/readyz"]
