"""Service settings: environment variables `PLANNER_*`, overridden by `planner-service serve` flags.

Every knob of the service lives here with its unit in the name; `create_app(settings)` receives one
`Settings` object, nothing reads the environment anywhere else. Defaults suit one 2 Hz vehicle fleet served
from one device: a request deadline below the 500 ms frame budget, a short bounded queue, a 32 MiB body
limit (24 full-HD JPEGs are 4-8 MB; base64 JSON adds a third). Every input has a cost budget known before
the expensive step: header bytes and time before a request exists, body bytes (each and all in flight) before
they are read, multipart part counts while parsing, decoded bytes before decoding.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

B64TOKEN = r"[A-Za-z0-9\-._~+/]+=*"  # RFC 6750 section 2.1: what a bearer credential can carry


class Settings(BaseSettings):
    # hide_input_in_errors: a refused api_token never reaches a log or a terminal
    model_config = SettingsConfigDict(env_prefix="PLANNER_", extra="forbid", hide_input_in_errors=True)

    # -- model -----------------------------------------------------------------------------------
    checkpoint: Path | None = Field(None, description="checkpoint directory; None = the embedded default")
    device: str = Field("cpu", description="torch device of the inference worker, e.g. cpu, cuda, cuda:1")
    dtype: Literal["float32", "bfloat16", "float16"] | None = Field(
        None, description="None = the checkpoint's, or float32 where the device has no native kernels for it")
    engine: Literal["eager", "compile", "cuda-graph"] = Field(
        "eager", description="core generation engine; a non-eager one is checked against eager at start-up")
    warmup_iters: int = Field(2, ge=0, description="full plans run before ready (allocator, kernels, caches)")
    imagine: bool = Field(False, description="serve POST /v1/imagine (a two-branch checkpoint only): each request "
                                             "costs a full joint pass and a VAE decode")
    self_check_tolerance: float = Field(
        1e-4, gt=0, description="max |cached - masked joint| action velocity at start-up (float32; x100 in 16-bit)")

    # -- transport -------------------------------------------------------------------------------
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    health_port: int | None = Field(
        8002, ge=0, le=65535, description="the health listener: /v2/health/*, /metrics with a connection cap of "
                                          "their own (a flood of the API port cannot fail the probes); off = none")
    health_host: str | None = Field(None, description="the health listener's bind address; None = host")
    api_token: SecretStr | None = Field(None, description="bearer token required on every route but health")
    docs_public: bool = Field(False, description="serve /docs, /redoc and /openapi.json without the bearer token")
    max_body_bytes: int = Field(32 * 2**20, gt=0, description="larger bodies get 413 before parsing")
    max_inflight_body_bytes: int = Field(
        64 * 2**20, gt=0, description="bodies being read or decoded, all requests together (declared length, or "
                                      "max_body_bytes when chunked); beyond it 503 busy before reading")
    max_inflight_bodies: int = Field(16, ge=1, description="requests reading or decoding a body at once")
    max_parts: int = Field(32, ge=2, description="multipart parts per body (a plan needs 25)")
    max_part_header_bytes: int = Field(2048, ge=128, description="header bytes per multipart part")
    header_timeout_s: float = Field(5.0, gt=0, description="a connection must send a request's headers within this")
    keep_alive_timeout_s: int = Field(5, ge=1, description="an idle keep-alive connection is closed after this")
    max_header_bytes: int = Field(16 * 2**10, ge=1024, description="request line + headers; larger closes with 400")
    max_connections: int = Field(256, ge=1, description="open connections (and running requests) at most; "
                                                        "uvicorn answers 503 beyond")
    decode_threads: int = Field(4, ge=1, description="threads decoding JPEG/PNG (they release the GIL)")
    decode_backlog_images: int = Field(48, ge=1, description="images waiting or decoding at once; a request whose "
                                                             "images do not fit gets 503 busy")
    max_image_decoded_bytes: int = Field(64 * 2**20, gt=0, description="decode memory of one image (output, "
                                         "coefficient buffers, conversion copies, resize), from its header")
    max_inflight_decoded_bytes: int = Field(64 * 2**20, gt=0, description="decode memory of the images decoding "
                                            "at once, all requests together; an image waits for room")
    max_request_decoded_bytes: int = Field(384 * 2**20, gt=0, description="decoded size of a request's images")
    fast_decode: bool = Field(True, description="JPEG decode at reduced scale when it still covers the resize")

    # -- execution -------------------------------------------------------------------------------
    max_queue_size: int = Field(8, ge=1, description="queued plans beyond this get 503 + Retry-After")
    max_batch_size: int = Field(1, ge=1, description="plans the worker may run as one batch")
    max_queue_delay_ms: float = Field(0.0, ge=0, description="how long the worker waits to fill a batch")
    default_timeout_ms: float = Field(450.0, gt=0, description="deadline when the request names none")
    admission: bool = Field(True, description="refuse at arrival what the measured service times say will be late")
    admission_quantile: float = Field(0.9, gt=0, le=1, description="service-time quantile admission plans with")
    admission_error_quantile: float | None = Field(None, gt=0, le=1, description="widen the estimate by this "
                                                   "quantile of its own recent errors (sample / estimate); "
                                                   "none: the plain estimate")
    response_margin_ms: float = Field(
        15.0, ge=0, description="the server decides plan or 503 this long before a request's deadline: shaping and "
                                "sending the answer, and the wait before an overloaded event loop sees the request")
    max_timeout_ms: float = Field(10_000.0, gt=0, description="largest deadline a client may ask for")
    retry_after_s: int = Field(1, ge=0, description="Retry-After on 503 answers")
    drain_timeout_s: float = Field(30.0, ge=0, description="SIGTERM: how long in-flight work may take")

    # -- streaming sessions ----------------------------------------------------------------------
    max_vehicles: int = Field(64, ge=1, description="concurrent sessions (4 mosaics each: ~7 MB at 448x224)")
    session_ttl_s: float = Field(30.0, gt=0, description="an idle session is forgotten after this")
    session_max_gap_s: float = Field(1.25, gt=0, description="a larger frame-timestamp gap restarts history")

    log_level: Literal["debug", "info", "warning", "error"] = "info"
    access_log: bool = Field(True, description="one INFO line per API request (logger planner_service.access), "
                                               "written off the event loop; dropped and counted if the log stalls")

    @field_validator("api_token")
    @classmethod
    def _bearer_syntax(cls, token: SecretStr | None) -> SecretStr | None:
        """A token no `Authorization: Bearer` header can carry would refuse every request: refused at start-up."""
        if token is not None and not re.fullmatch(B64TOKEN, token.get_secret_value()):
            raise ValueError("must be an RFC 6750 bearer token: one or more of A-Z a-z 0-9 - . _ ~ + /, then "
                             "optional '=' padding (no spaces, not empty)")
        return token

    @field_validator("health_port", mode="before")
    @classmethod
    def _health_port_off(cls, value):
        """PLANNER_HEALTH_PORT=off (or empty): no health listener."""
        return None if isinstance(value, str) and value.strip().lower() in ("", "off", "none") else value
