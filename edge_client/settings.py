"""Settings of the edge service, from the environment (prefix ``EDGECLOUD_EDGE_``) or arguments."""

from __future__ import annotations

import math
import os
import socket
from pathlib import Path
from typing import Literal

from pydantic import Field, FilePath, SecretStr, field_validator, model_validator
from pydantic_settings import SettingsConfigDict

from selector.policies import ServingEstimator, ServingPolicy
from serving.auth import TokenFileError, read_token_file
from serving.settings import ServiceSettings

__all__ = ["DEFAULT_LAM", "EdgeSettings"]

#: The edge's default lambda = beta / alpha (loss units per second of c_slow). The paper's beta (3e-4) makes
#: every cloud call pay at the latencies measured here, so the selector would offload every frame; at this
#: lambda it grades: with a c_slow of 25 to 50 ms (the cloud on this machine) the threshold (2.5e-3 to 5e-3)
#: lies inside the range of the shipped table's expected gaps (7.2e-4 to 8.4e-2), between the day conditions'
#: mean gap (2.5e-3 to 3.1e-3) and the night's (2.9e-2; README, "Can the edge tell one frame from another?").
DEFAULT_LAM = 0.1

PolicyName = ServingPolicy
EstimatorName = ServingEstimator


class EdgeSettings(ServiceSettings):
    """Example::

        EDGECLOUD_EDGE_CLOUD_URL=http://cloud:8001 EDGECLOUD_EDGE_CLOUD_TOKEN=s3cret edgecloud-edge
    """

    model_config = SettingsConfigDict(env_prefix="EDGECLOUD_EDGE_", extra="forbid")

    port: int = Field(8000, ge=1, le=65535)
    threads: int = Field(1, ge=1, le=64, description="torch intra-op threads of the fast tier: one, because the "
                         "edge's parallelism is across frames (decoding threads beside the forward pass); a "
                         "second intra-op thread only competes with them for the cores")
    quant_engine: Literal["auto", "x86", "fbgemm", "onednn", "qnnpack"] = Field(
        "auto", description="torch's quantized engine for the int8 fast tier; auto: x86, under which the model card "
        "and the selector's table were measured, where this torch has it (else fbgemm, onednn, then qnnpack: their "
        "answers differ in the last digits, see edgecloud-perception bench --engines)")
    cloud_url: str = "http://127.0.0.1:8001"
    cloud_token: SecretStr = Field(..., description="the cloud's bearer token; never logged")
    cloud_ca: FilePath | None = Field(None, description="CA bundle (PEM) that the cloud's HTTPS certificate must be "
                                      "signed by (make certs: certs/ca.pem); unset: the system's CAs")
    robot_tokens_file: FilePath | None = Field(None, description="file of robot_id:token lines: POST /v1/infer "
                                               "then needs one of the tokens as a bearer token; unset: open to "
                                               "anyone (a warning at start)")
    connect_timeout_s: float = Field(0.5, gt=0, le=60)
    read_timeout_s: float = Field(2.0, gt=0, le=600)
    breaker_failures: int = Field(3, ge=1, description="consecutive failures that open the circuit")
    breaker_reset_s: float = Field(2.0, gt=0, description="how long the circuit stays open before a trial")

    # the measured c_slow
    cost_mode: Literal["ewma", "quantile"] = "ewma"
    cost_ewma_weight: float = Field(0.2, gt=0, le=1)
    cost_window: int = Field(64, ge=1)
    cost_quantile: float = Field(0.9, ge=0, le=1)
    congestion_aware: bool = Field(True, description="c_slow is the expected latency of a call made now, the "
                                   "measured one scaled by the calls in flight (selector.cost.Congestion)")
    cloud_max_in_flight: int = Field(8, ge=1, description="cloud calls at once; a frame the policy would send "
                                     "beyond it is answered by the fast model (shed, and said so)")
    cost_max_age_s: float = Field(2.0, gt=0, description="a c_slow older than this is refreshed by a probe")
    probe_interval_s: float = Field(0.5, gt=0, description="how often the prober checks for staleness")

    # the policy
    policy: PolicyName = "selector"
    estimator: EstimatorName = "empirical"
    lam: float = Field(DEFAULT_LAM, gt=0, description="lambda = beta / alpha: loss units per second of c_slow")
    target_slow_share: float | None = Field(
        None, ge=0, le=1, description="instead of lambda: offload this share of frames, those with the highest "
        "estimated gaps (a cut on the score at the calibration frames' quantile)")
    random_seed: int = 0
    calibration: Path | None = Field(None, description="selector calibration JSON (default: the shipped one)")

    # learning on the job (edge_client.learning)
    online_learning: bool = Field(False, description="update the selector's gap table from the cloud's answers")
    online_half_life: float = Field(2000.0, gt=0, description="samples after which old evidence counts half")
    online_prior_weight: float = Field(30.0, gt=0, description="the shipped table's value, worth this many samples")
    online_refit_s: float = Field(1.0, gt=0, description="how often the table is refitted (off the request path)")
    explore_share: float = Field(0.02, ge=0, le=1, description="share of locally kept frames sent anyway, in "
                                 "the background (shadow calls; answers unchanged)")
    explore_max_in_flight: int = Field(2, ge=1, description="shadow calls at once")
    drift_threshold: float = Field(10.0, gt=0, description="the CUSUM alarm threshold h (standard deviations)")
    drift_warmup: int = Field(200, ge=2, description="samples that set the residuals' reference")
    drift_reanchor: bool = Field(True, description="on the drift alarm, drop the evidence from before the change "
                                 "and let no row of the learned table fall back below the gaps seen since")
    drift_anchor_weight: float = Field(5.0, gt=0, description="after the alarm: the fallback's worth in samples")
    state_dir: Path | None = Field(None, description="where the learned table is kept across restarts")
    admin_token: SecretStr | None = Field(None, description="bearer token of the admin endpoints (reset the "
                                          "learned table); without one they are refused")

    name: str | None = Field(None, description="this edge's name in its fleet group and in its answers "
                             "(default: host-pid)")
    fleet_group: str | None = Field(None, description="share the robots with the other live edges of this group "
                                    "(Zenoh liveliness; each robot answered by one edge, edge_client.fleet)")

    batch_max_size: int = Field(8, ge=1, le=256, description="largest micro-batch of the fast tier (1: no "
                                "batching, one frame per forward pass)")
    batch_max_wait_ms: float = Field(0.0, ge=0, le=1000, description="longest wait to fill a batch; 0 batches "
                                     "only the frames already waiting (no latency added at low load)")
    decode_workers: int = Field(2, ge=1, le=64, description="threads decoding and preprocessing frames, off the "
                                "event loop")
    max_in_flight: int = Field(32, ge=1, description="HTTP requests admitted at once; more wait for a slot, unread")
    admission_wait_s: float = Field(1.0, ge=0, le=60, description="how long a request past max_in_flight waits for "
                                    "a slot, its body unread, before its 503 (0: refused at once)")
    max_waiting: int = Field(1024, ge=0, description="requests waiting for a slot at once; more get a 503 at "
                             "once (each holds its socket and a little over 64 kB of its body)")

    @field_validator("lam")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("lam must be finite")
        return v


    @model_validator(mode="after")
    def _check_robot_tokens(self) -> EdgeSettings:
        # a bad file fails here, naming the variable that set it; the tokens are not kept: the app's
        # serving.auth.TokenFile holds them (and reads the file again when it changes)
        if self.robot_tokens_file is not None:
            try:
                read_token_file(self.robot_tokens_file)
            except TokenFileError as exc:
                raise ValueError(f"robot_tokens_file (EDGECLOUD_EDGE_ROBOT_TOKENS_FILE): {exc}") from None
        return self

    @field_validator("name", "fleet_group")
    @classmethod
    def _key_chunk(cls, v: str | None) -> str | None:
        if v is not None and (not v or any(c in v for c in "/*$?# ")):
            raise ValueError("must be a non-empty Zenoh key chunk: no '/', '*', '$', '?', '#' or space")
        return v

    @property
    def edge_name(self) -> str:
        """:attr:`name`, or host-pid (unique per process on a host, and per pod on Kubernetes)."""
        return self.name or f"{socket.gethostname()}-{os.getpid()}"
