"""Response shaping, transport-free: the fields of a plan answer and the model identity, from a `Plan` and the
planner's model card (`Planner.card()`).

Used by the HTTP routes and by the offline plan (`planner-service plan`), so both answer the same JSON. What it
does not know: HTTP, the queue, how the timings outside the model (decode, queue, total) were measured.
Units: metres, radians, seconds for poses and their times; milliseconds for timings.
"""

from __future__ import annotations

from planner_service.config import STAGES

IDENTITY = ("name", "version", "sha256", "trained")


def model_info(card: dict) -> dict:
    """schemas.ModelInfo fields (name, version, sha256, trained) of a model card."""
    return {"name": card["name"], "version": str(card["version"]), "sha256": card["sha256"],
            "trained": bool(card["trained"])}


def pose_list(times, poses) -> list[dict]:
    """schemas.Pose fields of (K,) times and (K, 3) poses."""
    return [{"t": float(t), "x": float(p[0]), "y": float(p[1]), "heading": float(p[2])} for t, p in zip(times, poses)]


def response_fields(plan, model: dict, rid: str, decode_ms: float, queue_ms: float, total_ms: float) -> dict:
    """The fields every plan response shares (schemas.PlanResponse), from a planner.Plan."""
    trajectory = pose_list(plan.times, plan.poses)
    timing = {k: plan.timing_ms[k] for k in STAGES}
    out = {
        "request_id": rid, "trajectory": trajectory, "navsim_trajectory": trajectory[:len(plan.navsim)],
        "seed": plan.seed, "timing_ms": {"decode": decode_ms, **timing, "queue": queue_ms, "total": total_ms},
        "model": model,
    }
    if plan.attention is not None:  # asked for with `explain`
        out["attention"] = plan.attention
    return out
