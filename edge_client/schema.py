"""What goes into and comes out of the edge for one frame, whatever the transport.

``Overrides`` is what a request may change (the HTTP query string, a Zenoh frame's attachment). ``EdgeResult``
is the answer: the service builds it, the HTTP endpoint declares it as its response model and the Zenoh bridge
publishes its JSON, so the two transports answer with one schema.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from selector import Decision
from selector.policies import ServingEstimator, ServingPolicy

__all__ = ["DecisionRecord", "EdgeResult", "FastPrediction", "Latency", "Normalized", "Overrides", "Prediction",
           "SlowPrediction"]


class Overrides(BaseModel):
    """Per-request choices, like a router's model string; ``None`` keeps the service default.

    The one definition of what a request may override: the HTTP endpoint reads it from the query string (a
    FastAPI query model), the Zenoh bridge from a frame's attachment (``model_validate``); both refuse the
    same values with the same ``invalid_parameter`` error."""

    model_config = ConfigDict(frozen=True, extra="ignore")

    policy: ServingPolicy | None = Field(default=None, description="selector, fast, slow or random")
    estimator: ServingEstimator | None = Field(default=None, description="empirical, dnn_bound or lr_bound")
    lam: float | None = Field(default=None, gt=0, allow_inf_nan=False,
                              description="lambda = beta / alpha, per second of c_slow")
    target_share: float | None = Field(default=None, ge=0, le=1, description="instead of lambda: the share of frames "
                                       "to offload (selector only)")


class Normalized(BaseModel):
    """The model's outputs in its training units: ``d / 10 m`` and ``theta / 30 deg``."""

    d: float
    theta: float


class Prediction(BaseModel):
    """A runway pose: cross-track error ``d_m`` (metres) and heading error ``theta_deg`` (degrees), in the sign
    of the models' scene (the shipped ``xplane`` models: TaxiNet's, ``d`` positive left of the centerline)."""

    d_m: float
    theta_deg: float
    normalized: Normalized


class FastPrediction(Prediction):
    scores: dict[str, float] | None = Field(default=None, description="the fast tier's own error signals "
                                            "(for example gap_head), when it emits any")


class SlowPrediction(Prediction):
    server_timings: dict[str, Any] = Field(default_factory=dict, description="the cloud's own stage timings")
    replica: str | None = Field(default=None, description="the cloud process (Ray Serve replica) that answered")


class DecisionRecord(BaseModel):
    """:class:`selector.Decision` as JSON (non-finite figures as ``null``), and which learned table decided."""

    model: Literal["fast", "slow"]
    loss_gap: float | None
    threshold: float | None
    c_slow: float | None
    lam: float
    policy: str
    estimator: str | None
    reason: str
    score: str | None = None
    score_value: float | None = None
    target_share: float | None = None
    score_threshold: float | None = None
    table_version: int | None = Field(default=None, description="the version of the online table that decided, "
                                      "when one did")

    @classmethod
    def of(cls, decision: Decision, table_version: int | None = None) -> DecisionRecord:
        return cls.model_validate(decision.to_dict() | {"table_version": table_version})

    @property
    def use_slow(self) -> bool:
        """The policy chose the cloud (whether or not the cloud then answered: see ``EdgeResult.degraded``)."""
        return self.model == "slow"


class Latency(BaseModel):
    fast_ms: float = Field(description="decode, preprocess and the fast model, queueing included")
    fast_inference_ms: float = Field(description="the fast model alone")
    decision_ms: float
    cloud_ms: float = Field(description="the cloud round trip (0 when the cloud did not answer)")
    total_ms: float


class EdgeResult(BaseModel):
    """The edge's answer to one frame: what it answers (``prediction``, from ``model``), why, and both tiers'
    outputs. ``degraded`` means the policy chose the cloud but the cloud failed, so the fast model answered."""

    model: Literal["fast", "slow"]
    prediction: Prediction
    decision: DecisionRecord
    fast: FastPrediction
    slow: SlowPrediction | None
    degraded: bool
    degraded_reason: str | None
    latency_ms: Latency
    frame: dict[str, Any] | None = Field(default=None, description="Zenoh frames: robot, frame id and timestamps")
