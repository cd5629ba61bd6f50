"""Request and response models of the HTTP API (pydantic v2; unknown fields are refused everywhere).

Ego state, in the current rear-axle frame (x forward, y left), SI units:
- `command`: "left" | "straight" | "right" | "unknown", or the 4-value one-hot in that order;
- `velocity` [vx, vy] m/s and `acceleration` [ax, ay] m/s^2, finite and physically plausible
  (|component| <= 70 m/s and <= 20 m/s^2). Values outside are refused, never clipped; inside, the model's
  min-max normalization saturates at its training range as the paper's does.
Numbers in requests are strict: a number must be a JSON number (the string "8.0" or `true` is refused, never
coerced) and an integer (`seed`) a JSON integer (7, not 7.0 or "7").
Poses: x, y in metres, heading in radians wrapped to (-pi, pi], t in seconds after the current frame.
Image parts are not part of these models: they travel as multipart parts or base64 strings (see server/parsing.py). Shared by the server and the client; it imports neither.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, WithJsonSchema, field_validator

COMMANDS = ("left", "straight", "right", "unknown")
MAX_SPEED = 70.0  # m/s per component (252 km/h)
MAX_ACCEL = 20.0  # m/s^2 per component (~2 g)
MAX_SEED = 2**63 - 1

MAX_IMAGES = 64  # base64 images per JSON body (a plan needs 24): bounds the validation work

Number = Annotated[float, Strict()]  # a JSON number (an integer is a number too); never a string or a bool
Speed = Annotated[float, Strict(), Field(ge=-MAX_SPEED, le=MAX_SPEED, allow_inf_nan=False)]
Accel = Annotated[float, Strict(), Field(ge=-MAX_ACCEL, le=MAX_ACCEL, allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


_ONE_HOTS = [[float(i == k) for i in range(4)] for k in range(4)]
# The schema says exactly what the validator accepts: a name, or one of the four one-hot vectors.
_COMMAND_SCHEMA = {"anyOf": [{"type": "string", "enum": list(COMMANDS)},
                             {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4,
                              "enum": _ONE_HOTS}],
                   "description": "a command name, or its one-hot [left, straight, right, unknown]"}


class EgoState(_Strict):
    command: Annotated[Literal["left", "straight", "right", "unknown"] | list[Number], WithJsonSchema(_COMMAND_SCHEMA)]
    velocity: tuple[Speed, Speed] = Field(description="[vx, vy] in m/s, rear-axle frame")
    acceleration: tuple[Accel, Accel] = Field(description="[ax, ay] in m/s^2, rear-axle frame")

    @field_validator("command")
    @classmethod
    def _one_hot(cls, v):
        if isinstance(v, list) and (len(v) != 4 or sorted(v) != [0.0, 0.0, 0.0, 1.0]):
            raise ValueError("a command one-hot has 4 values, one 1 and three 0 (left, straight, right, unknown)")
        return v

    def vector(self) -> list[float]:
        """The model's raw 8-vector [c1..c4, vx, vy, ax, ay]."""
        one_hot = self.command if isinstance(self.command, list) else [
            float(c == self.command) for c in COMMANDS]
        return [*one_hot, *self.velocity, *self.acceleration]


class _Deadline(_Strict):
    seed: Annotated[int, Strict()] | None = Field(None, ge=0, le=MAX_SEED,
                                                  description="noise seed; random when absent, returned")
    timeout_ms: Number | None = Field(None, gt=0, allow_inf_nan=False,
                                      description="deadline from arrival; X-Request-Timeout-Ms also works")
    explain: Annotated[bool, Strict()] | Literal["layers"] = Field(
        False, description="true: the answer's `attention` (the action tokens' attention shares per Euler step); "
                           '"layers": each layer\'s shares too')


class PlanRequest(_Deadline):
    """The JSON part `request` of POST /v1/plan."""

    ego_states: list[EgoState] = Field(description="one per history frame, oldest first (4)")


class PlanRequestJSON(PlanRequest):
    """POST /v1/plan as application/json: the same fields plus base64 images keyed `{camera}_{t}`."""

    images: dict[str, str] = Field(max_length=MAX_IMAGES, description="base64 JPEG/PNG per `{camera}_{t}`, t = 0 oldest")


class VehicleFrame(_Deadline):
    """The JSON part `request` of POST /v1/vehicles/{vehicle_id}/plan: one time step."""

    timestamp: Number = Field(allow_inf_nan=False, description="frame time in seconds, strictly increasing")
    ego_state: EgoState


class VehicleFrameJSON(VehicleFrame):
    images: dict[str, str] = Field(max_length=MAX_IMAGES, description="base64 JPEG/PNG per camera name")


class Pose(_Strict):
    t: float = Field(description="seconds after the current frame")
    x: float
    y: float
    heading: float


class Timing(_Strict):
    """Milliseconds. total = arrival to response; the gap to the other parts is HTTP and parsing."""

    decode: float = Field(description="body parse + image decode + resize + mosaic")
    vis_enc: float = Field(description="reference clip + VAE encode + tokenization (whole batch)")
    core_gen: float = Field(description="prefix pass + Euler steps (whole batch)")
    other: float = Field(description="state prep, transfers, SE(2) (whole batch)")
    queue: float = Field(description="waiting for the inference worker")
    total: float


class ModelInfo(_Strict):
    name: str
    version: str
    sha256: str
    trained: bool


class AttentionShares(_Strict):
    """Where the action tokens' attention went, averaged over heads and action queries; the shares sum to 1."""

    state: float = Field(description="the state tokens' share")
    actions: float = Field(description="the action tokens' own share")
    cameras: dict[str, list[float]] = Field(description="per camera, one share per reference latent frame")


class AttentionStep(AttentionShares):
    """One Euler step's shares, averaged over layers; `layers` (asked with explain "layers") each layer's."""

    layers: list[AttentionShares] | None = None


class Attention(_Strict):
    steps: list[AttentionStep] = Field(description="one entry per Euler step, in order")


class PlanResponse(_Strict):
    request_id: str
    trajectory: list[Pose] = Field(description="12 poses at 0.5 s steps")
    navsim_trajectory: list[Pose] = Field(description="the first 8 poses: the NAVSIM 4 s trajectory")
    seed: int
    timing_ms: Timing
    model: ModelInfo
    attention: Attention | None = Field(None, description="present when the request set `explain`")


class ImagineTiming(Timing):
    vae_dec: float = Field(description="the VAE decode of the imagined future latents")


class ImagineResponse(PlanResponse):
    """POST /v1/imagine as JSON: the plan, the joint path's own plan and the imagined views as base64 PNGs. As
    multipart (Accept: multipart/form-data) the same fields except `frames` in the part `response`, then one PNG part
    per frame under the same keys."""

    timing_ms: ImagineTiming
    future_trajectory: list[Pose] = Field(description="the joint path's plan (within the self-check tolerance of "
                                                      "`trajectory`, the deployed path's)")
    frames: dict[str, str] | None = Field(None, description="base64 PNG per `{camera}_{t}`, t = 0 the first future "
                                                            "frame, 0.5 s after the current one")


class VehiclePlanResponse(PlanResponse):
    vehicle_id: str
    history_frames: int = Field(description="real frames in the history the plan used")
    history_padded: bool = Field(description="true when the oldest frame was repeated to fill the history")
    history_reset: bool = Field(description="true when this frame started the history (new session or gap)")


class ErrorDetail(_Strict):
    code: str
    message: str
    field: str | None = None
    camera: str | None = None
    frame: int | None = None


class ErrorResponse(_Strict):
    error: ErrorDetail


class OIPError(BaseModel):
    """An error under /v2, as the Open Inference Protocol says."""

    error: str


class ModelCard(BaseModel):
    """GET /v1/model: the served checkpoint, its config summary, device and dtype, execution settings and the
    start-up report (load time, warm-up plans, self-check)."""

    name: str
    version: str
    sha256: str
    trained: bool
    preset: str
    config: dict
    device: str
    dtype: str
    branches: list[str]
    parameters: int
    engine: str
    step_kernels: str = Field(description="the kernels running the action steps' few-row GEMMs and attention")
    prompt_keys: int = Field(description="keys each cross-attention reads: text_len, or the prompt's distinct "
                                         "rows where its zero padding is merged into one")
    execution: dict
    startup: dict


class Live(BaseModel):
    live: bool
    status: str | None = Field(None, description="present when start-up failed")


class Ready(BaseModel):
    ready: bool
    status: Literal["loading", "warming", "ready", "draining", "failed"]


class ModelReady(BaseModel):
    name: str
    ready: bool


class ServerMetadata(BaseModel):
    name: str
    version: str
    extensions: list[str]


class TensorMetadata(BaseModel):
    name: str
    datatype: str
    shape: list[int]


class ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[TensorMetadata]
    outputs: list[TensorMetadata]


class TensorConfig(BaseModel):
    name: str
    data_type: Literal["TYPE_STRING", "TYPE_FP32", "TYPE_INT64"]
    dims: list[int]
    optional: bool | None = Field(None, description="inputs only: whether a request may leave it out")


class ModelConfig(BaseModel):
    """Triton's model configuration (the tensor specs): `max_batch_size` 0, the shapes hold no batch dimension."""

    name: str
    platform: str
    max_batch_size: int
    input: list[TensorConfig]
    output: list[TensorConfig]


class StatDuration(BaseModel):
    count: int
    ns: int


class ModelStatistics(BaseModel):
    name: str
    version: str
    inference_count: int = Field(description="plans run")
    execution_count: int = Field(description="worker batches run")
    inference_stats: dict[Literal["success", "fail", "queue", "compute_input", "compute_infer"], StatDuration]


class InferenceStatistics(BaseModel):
    """Triton's statistics extension: `success.ns` holds every plan answer's time, failures included (answers
    are timed by route, not by outcome), so `fail.ns` is 0."""

    model_stats: list[ModelStatistics]


class RepositoryModel(BaseModel):
    name: str
    version: str
    state: Literal["READY", "UNAVAILABLE"]
    reason: str


class InferOutput(BaseModel):
    name: Literal["trajectory", "navsim_trajectory", "seed", "attention"]
    datatype: Literal["FP32", "INT64"]
    shape: list[int]
    data: list[float] | None = Field(None, description="row-major, flat (JSON outputs)")
    parameters: dict | None = Field(None, description="`binary_data_size` of a binary output")


class InferResponse(BaseModel):
    """POST /v2/models/{name}/infer: `parameters` carry the timing breakdown (`*_ms`) and the checkpoint's
    `sha256` and `trained` flag."""

    model_config = ConfigDict(protected_namespaces=())

    model_name: str
    model_version: str
    id: str
    parameters: dict
    outputs: list[InferOutput]
