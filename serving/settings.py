"""What the two services' settings share: the listener (and its HTTPS), the admin port, the HTTP server's
keep-alive, the model assets, the input limits, Zenoh (and its links' security) and the log level. Each service
adds its own fields and its environment prefix."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, FilePath, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from serving.http import SERVER_KEEP_ALIVE_S
from serving.zenoh_util import ZenohSettingError, ZenohSettings, read_password_file

__all__ = ["ServiceSettings"]


class ServiceSettings(BaseSettings):
    # a validation error shows the field's name, not the value it was given (a token, a password)
    model_config = SettingsConfigDict(hide_input_in_errors=True)

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    tls_cert: FilePath | None = Field(None, description="serve HTTPS with this certificate (PEM; make certs: "
                                      "certs/<service>-https.pem); unset: plain HTTP")
    tls_key: FilePath | None = Field(None, description="the private key (PEM) of tls_cert")
    admin_port: int | None = Field(None, ge=1, le=65535, description="serve the admin surface (/metrics; on the "
                                   "edge also /v1/telemetry and /v1/selector/*) on this port only, and not on "
                                   "port; unset: every path on port")
    admin_host: str | None = Field(None, description="bind address of admin_port (default: host)")
    keep_alive_s: float = Field(SERVER_KEEP_ALIVE_S, gt=0, le=3600,
                                description="how long an idle HTTP connection stays open; longer than every "
                                "client pool's expiry, so that no client sends on a connection being closed")
    http_stack: Literal["standard", "asyncio"] = Field(
        "standard", description="standard: uvicorn's uvloop event loop and httptools parser; asyncio: the "
        "pure-Python asyncio loop and h11 (what uvicorn runs without its standard extra)")
    assets: Path | None = Field(None, description="folder of the shipped models (default: the package's)")
    threads: int = Field(2, ge=1, le=64, description="torch intra-op threads")
    png_decoder: Literal["auto", "pil"] = Field(
        "auto", description="auto: 8-bit RGB PNGs are decoded by libspng (imagecodecs; the same pixels in less CPU), "
        "everything else by Pillow; pil: Pillow for every image")
    max_body_bytes: int = Field(8 * 1024 * 1024, ge=1024)
    max_pixels: int = Field(40_000_000, ge=64)
    zenoh_enabled: bool = False
    zenoh_mode: str = "peer"
    zenoh_connect: list[str] = Field(default_factory=list)
    zenoh_listen: list[str] = Field(default_factory=list)
    zenoh_tls_root_ca: Path | None = Field(None, description="PEM of the CA that signed the router's certificate "
                                           "(needed by tls/ endpoints and mTLS)")
    zenoh_tls_cert: Path | None = Field(None, description="this service's certificate (PEM), for mTLS or a tls/ "
                                        "listener")
    zenoh_tls_key: Path | None = Field(None, description="the private key (PEM) of zenoh_tls_cert")
    zenoh_tls_mtls: bool = Field(False, description="mutual TLS: show zenoh_tls_cert to the router")
    zenoh_user: str | None = Field(None, description="username for the router's user/password authentication "
                                   "(and its access control's subject)")
    zenoh_password: SecretStr | None = Field(None, description="password of zenoh_user; never logged")
    zenoh_password_file: Path | None = Field(None, description="a file holding zenoh_user's password alone (a "
                                             "compose or Kubernetes secret), instead of zenoh_password")
    zenoh_auth_dictionary: Path | None = Field(None, description="user:password file, when this service is the "
                                               "router others connect to")
    zenoh_acl: Path | None = Field(None, description="JSON5 access_control file, when this service is the router")
    telemetry_period_s: float = Field(1.0, gt=0)
    log_level: str = "info"

    @field_validator("zenoh_mode")
    @classmethod
    def _mode(cls, v: str) -> str:
        if v not in ("peer", "client", "router"):
            raise ValueError("zenoh_mode must be peer, client or router")
        return v

    @model_validator(mode="after")
    def _listeners(self) -> ServiceSettings:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key go together: set both for HTTPS, or neither")
        if self.admin_port is not None and self.admin_port == self.port:
            raise ValueError("admin_port must differ from port")
        return self

    @property
    def scheme(self) -> str:
        """``https`` when this service serves TLS, else ``http``."""
        return "http" if self.tls_cert is None else "https"

    @model_validator(mode="after")
    def _zenoh_security(self) -> ServiceSettings:
        if self.zenoh_enabled:  # the files are checked when the session will be opened
            try:
                self.zenoh  # noqa: B018 - builds and checks the settings
            except ZenohSettingError as exc:
                name = f"zenoh_{exc.setting}"
                env = f"{self.model_config.get('env_prefix', '')}{name}".upper()
                raise ValueError(exc.named(f"{name} ({env})")) from None
        return self

    @property
    def zenoh(self) -> ZenohSettings:
        password = self.zenoh_password
        if self.zenoh_password_file is not None:
            if password is not None:
                raise ZenohSettingError("password_file", "zenoh_password and zenoh_password_file are exclusive")
            try:
                password = read_password_file(self.zenoh_password_file)
            except ZenohSettingError as exc:
                raise ZenohSettingError("password_file", exc.problem) from None
        return ZenohSettings(self.zenoh_mode, tuple(self.zenoh_connect), tuple(self.zenoh_listen),
                             tls_root_ca=self.zenoh_tls_root_ca, tls_cert=self.zenoh_tls_cert,
                             tls_key=self.zenoh_tls_key, tls_mtls=self.zenoh_tls_mtls, user=self.zenoh_user,
                             password=password, auth_dictionary=self.zenoh_auth_dictionary,
                             acl=self.zenoh_acl)
