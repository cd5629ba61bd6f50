"""Fuzz targets over what a client controls, each a function of one input's bytes.

A target returns normally when the service answers the input, or refuses it the way it refuses bad client input
(`InputError` from the image checks, a `ServiceError` subclass from body parsing: 4xx answers). Any other
exception, a crash (SIGSEGV/SIGABRT in a decoder), a hang or excessive memory is a finding.

- `image`: one image through `decode_view` (header checks + decode + resize + crop) with the tiny preset (resize
  65x37), so a decode is cheap; `image-demo` the same with the default checkpoint's sizes (455x256). An input of
  even length is decoded on the fast path (reduced-scale JPEG), an odd one at full scale.
- `multipart`, `json`: a framed /v1 request (bodies.py: `"<plan|step> <content-type>\\n<body>"`) through
  `split_body` with the route's request models and part limits, then, as the routes do, the history length check
  and `decode_frames` / `decode_camera_set`.
- `oip`: a framed Open Inference Protocol request (`"<content-type>\\t<header length or ->\\n<body>"`, JSON or
  the binary tensor extension) through `parse_infer`, then `decode_frames`.
- `mutate`: structure-aware: the input picks a seed image and edits its header fields and markers (mutate.py)
  before `decode_view`.
- `selftest` and `raw-jpeg` are for testing the harness, never in a campaign: `selftest` aborts, raises, hangs
  or allocates on marker inputs; `raw-jpeg` decodes a JPEG with simplejpeg at a reduced scale, bypassing the
  service's header checks.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from functools import cache

import simplejpeg

from fuzz import bodies, forge
from fuzz.mutate import mutated
from planner_service import schemas
from planner_service.config import preset
from planner_service.preprocess import DecodeStopped, InputError, decode_camera_set, decode_frames, decode_view
from planner_service.server import oip
from planner_service.server.errors import InvalidInput, ServiceError
from planner_service.server.parsing import split_body
from planner_service.server.settings import Settings

TINY, DEMO = preset("tiny"), preset("demo")
REFUSALS = (InputError, ServiceError, DecodeStopped)  # the service's own answers to bad input
_FIELDS = Settings.model_fields
MAX_PARTS, MAX_PART_HEADER = _FIELDS["max_parts"].default, _FIELDS["max_part_header_bytes"].default


class Inline(Executor):
    """Runs each job at submit: decode_frames without threads, so a crash is in the input's own thread and no
    pool outlives a fork."""

    def submit(self, fn, /, *args, **kwargs):
        f = Future()
        try:
            f.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller through the future
            f.set_exception(exc)
        return f


INLINE = Inline()


@dataclass(frozen=True)
class Target:
    name: str
    call: Callable[[bytes], object]
    seeds: Callable[[], Iterator[tuple[str, bytes]]]
    heavy: Callable[[int], Iterator[tuple[str, bytes]]] | None = None  # (bomb bytes): replayed, never mutated
    campaign: bool = True  # part of "all"
    mem_budget_mb: float = 100  # RSS one input may add (the service's bound): one image's 64 MiB decode and its copies
    warm: Callable[[], object] | None = None  # builds what every input shares, once per process before forking


    def __call__(self, data: bytes) -> None:
        """The libFuzzer entry point: a refusal is a correct answer."""
        try:
            self.call(data)
        except REFUSALS:
            pass

    def outcome(self, data: bytes) -> str:
        """"answered" or "refused:<code>"; anything else propagates."""
        try:
            self.call(data)
        except InputError as exc:
            return f"refused:{exc.code}"
        except ServiceError as exc:
            return f"refused:{exc.code}"
        except DecodeStopped:
            return "refused:stopped"
        return "answered"


# -- the calls -------------------------------------------------------------------------------------------------

def image(cfg):
    def call(data: bytes):
        return decode_view(data, cfg, "front", 0, fast=len(data) % 2 == 0)
    return call


def v1_request(data: bytes):
    """/v1/plan or streaming: body -> request model + images -> mosaics, as the routes' parse step does."""
    framed = bodies.unframe(data)
    if framed is None:
        return None
    head, body = framed
    route, _, content_type = head.partition(" ")
    step = route == "step"
    models = (schemas.VehicleFrame, schemas.VehicleFrameJSON) if step else (schemas.PlanRequest,
                                                                            schemas.PlanRequestJSON)
    req, images = split_body(content_type, body, *models, max_parts=MAX_PARTS, max_part_header_bytes=MAX_PART_HEADER)
    if step:
        return decode_camera_set(images, TINY, pool=INLINE)
    if len(req.ego_states) != TINY.history:
        raise InvalidInput(f"ego_states must hold {TINY.history} states", field="ego_states")
    return decode_frames(images, TINY, pool=INLINE)


def oip_request(data: bytes):
    framed = bodies.unframe(data)
    if framed is None:
        return None
    head, body = framed
    content_type, _, length = head.partition("\t")
    parsed = oip.parse_infer(content_type, None if length == "-" else length, body, TINY)
    return decode_frames(parsed.images, TINY, pool=INLINE)


@cache
def mutation_seeds() -> list[bytes]:
    """The image seeds the structure-aware target edits: valid and refused kinds, at the tiny preset's sizes."""
    return [data for name, data in forge.corpus(TINY) if "fullhd" not in name]


def mutate_call(data: bytes):
    return decode_view(mutated(data, mutation_seeds()), TINY, "front", 0, fast=len(data) % 2 == 0)


def mutate_seeds() -> Iterator[tuple[str, bytes]]:
    rng = __import__("random").Random(0)
    for i in range(64):
        yield f"fdp-{i:02d}", bytes(rng.randrange(256) for _ in range(96))


def selftest(data: bytes):
    """Marker inputs that misbehave on purpose, to prove the runner records each kind of finding."""
    if data.startswith(b"FUZZ-ABORT"):
        os.abort()
    if data.startswith(b"FUZZ-RAISE"):
        raise RuntimeError("selftest: an exception that is not a refusal")
    if data.startswith(b"FUZZ-HANG"):
        while True:
            time.sleep(0.01)
    if data.startswith(b"FUZZ-OOM"):
        return b"\x01" * (3 * 2**30)  # 3 GiB of touched pages
    if data.startswith(b"FUZZ-REFUSE"):
        raise InputError("undecodable", "selftest refusal")
    return None


def raw_jpeg(data: bytes):
    """simplejpeg's reduced-scale decode with no header checks in front (1/8 scale)."""
    try:
        w, h = simplejpeg.decode_jpeg_header(data)[:2]
        return simplejpeg.decode_jpeg(data, "BGR", min_width=-(-w // 8), min_height=-(-h // 8), strict=True)
    except ValueError as exc:
        raise InputError("undecodable", str(exc)) from None


def _seed_list(*items: tuple[str, bytes]) -> Callable[[], Iterator[tuple[str, bytes]]]:
    return lambda: iter(items)


TARGETS = {t.name: t for t in (
    Target("image", image(TINY), lambda: forge.corpus(TINY),
           lambda bomb: (x for x in forge.corpus(TINY, heavy=True, bomb_bytes=bomb) if x[0].startswith("heavy-"))),
    Target("image-demo", image(DEMO), lambda: forge.corpus(DEMO)),  # the heavy inputs are replayed by "image"
    Target("multipart", v1_request, lambda: bodies.seeds(TINY, "multipart")),
    Target("json", v1_request, lambda: bodies.seeds(TINY, "json")),
    Target("oip", oip_request, lambda: bodies.seeds(TINY, "oip")),
    Target("mutate", mutate_call, mutate_seeds, warm=mutation_seeds),
    Target("selftest", selftest, _seed_list(("plain", b"hello"), ("refuse", b"FUZZ-REFUSE")), campaign=False),
    Target("raw-jpeg", raw_jpeg, lambda: ((n, d) for n, d in forge.corpus(TINY) if d[:2] == b"\xff\xd8"),
           campaign=False),
)}
CAMPAIGN = [name for name, t in TARGETS.items() if t.campaign]


def get(name: str) -> Target:
    if name not in TARGETS:
        raise KeyError(f"unknown fuzz target {name!r}; targets are {sorted(TARGETS)}")
    return TARGETS[name]
