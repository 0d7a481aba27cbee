"""Settings of the cloud service, from the environment (prefix ``EDGECLOUD_CLOUD_``) or arguments."""

from __future__ import annotations

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import SettingsConfigDict

from serving.settings import ServiceSettings

__all__ = ["CloudSettings"]


class CloudSettings(ServiceSettings):
    """Example::

        EDGECLOUD_CLOUD_TOKEN=s3cret EDGECLOUD_CLOUD_PORT=8001 edgecloud-cloud
    """

    model_config = SettingsConfigDict(env_prefix="EDGECLOUD_CLOUD_", extra="forbid")

    port: int = Field(8001, ge=1, le=65535)
    #: Bearer token every /v1/infer request must carry; required, never logged.
    token: SecretStr
    batch_max_size: int = Field(8, ge=1, le=256, description="largest dynamic batch")
    batch_max_wait_ms: float = Field(2.0, ge=0, le=1000, description="longest wait to fill a batch")
    queue_limit: int = Field(256, ge=1, description="requests waiting beyond this get a 503")

    @field_validator("token")
    @classmethod
    def _token_not_empty(cls, v: SecretStr) -> SecretStr:
        if not v.get_secret_value():
            raise ValueError("token must not be empty")
        return v
