"""Service settings: environment variables `PLANNER_*`, overridden by `planner-service serve` flags.

Every knob of the service lives here with its unit in the name; `create_app(settings)` receives one
`Settings` object, nothing reads the environment anywhere else. Defaults suit one 2 Hz vehicle fleet served
from one device: a request deadline below the 500 ms frame budget, a short bounded queue, a 32 MiB body
limit (24 full-HD JPEGs are 4-8 MB; base64 JSON adds a third).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="PLANNER_", extra="forbid")

    # -- model -----------------------------------------------------------------------------------
    checkpoint: Path | None = Field(None, description="checkpoint directory; None = the embedded default")
    device: str = Field("cpu", description="torch device of the inference worker, e.g. cpu, cuda, cuda:1")
    dtype: Literal["float32", "bfloat16", "float16"] | None = Field(None, description="None = the config's")
    warmup_iters: int = Field(2, ge=0, description="full plans run before ready (allocator, kernels, caches)")
    self_check_tolerance: float = Field(
        1e-4, gt=0, description="max |cached - masked joint| action velocity at start-up (float32; x100 in 16-bit)")

    # -- transport -------------------------------------------------------------------------------
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    api_token: SecretStr | None = Field(None, description="bearer token required on every route but health")
    max_body_bytes: int = Field(32 * 2**20, gt=0, description="larger bodies get 413 before parsing")
    decode_threads: int = Field(4, ge=1, description="threads decoding JPEG/PNG (they release the GIL)")
    fast_decode: bool = Field(True, description="JPEG decode at reduced scale when it still covers the resize")

    # -- execution -------------------------------------------------------------------------------
    max_queue_size: int = Field(8, ge=1, description="queued plans beyond this get 503 + Retry-After")
    max_batch_size: int = Field(1, ge=1, description="plans the worker may run as one batch")
    max_queue_delay_ms: float = Field(0.0, ge=0, description="how long the worker waits to fill a batch")
    default_timeout_ms: float = Field(450.0, gt=0, description="deadline when the request names none")
    max_timeout_ms: float = Field(10_000.0, gt=0, description="largest deadline a client may ask for")
    retry_after_s: int = Field(1, ge=0, description="Retry-After on 503 answers")
    drain_timeout_s: float = Field(30.0, ge=0, description="SIGTERM: how long in-flight work may take")

    # -- streaming sessions ----------------------------------------------------------------------
    max_vehicles: int = Field(64, ge=1, description="concurrent sessions (4 mosaics each: ~7 MB at 448x224)")
    session_ttl_s: float = Field(30.0, gt=0, description="an idle session is forgotten after this")
    session_max_gap_s: float = Field(1.25, gt=0, description="a larger frame-timestamp gap restarts history")

    log_level: Literal["debug", "info", "warning", "error"] = "info"
