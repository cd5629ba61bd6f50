"""Closed-loop evaluation in the demo world: a policy drives held-out episodes through a tracker.

The planner drives 20 s at 2 Hz from the world's state after 1.5 s of expert driving (the history). Each tick:
render, plan, then a tracker follows the plan for 0.5 s (pure pursuit on the planned path, acceleration to the
planned distance). An episode ends at its first collision or off-road event. Per episode: collision, off-road (a
footprint corner past the road edge), lane keeping (share of ticks within 0.75 m of a lane centre; under a
left/right command a tick also counts when it brought the ego at least 0.1 m closer to the target lane's centre,
never merely for the command), the commanded lane change (the route's target lane reached, the world's own test:
in the lane and within 0.5 m of its centre, within `LANE_CHANGE_S` of the command's first tick; wrong way: more
than 1 m from the start lane's centre away from the target under the command), progress (metres along the road
over the expert's on the same seed, capped at 1) and a score in the spirit of NAVSIM's PDMS: NC x DAC x (5 EP +
2 LK + 5 CF) / 12 (no-collision and drivable-area multipliers; ego progress, lane keeping and the command followed,
CF = 1 without a commanded change or where the expert cannot complete it in time either, else 1 if the change
was completed in time and never the wrong way; `episode_score`). The
expert, the expert's plans (its own 12 next poses each tick, through the same tracker: what the loop scores when
the plan is right), constant velocity (straight, and on the yaw rate's arc) and the learned state-only MLP run
through the same loop. `drive_episode` also records the states a policy visits with the expert's future from each (a DAgger
round's data).
"""

from __future__ import annotations

import logging
import time

import numpy as np
import torch

from planner_service.demo.cameras import Mosaics, Scene
from planner_service.demo.data import ego_state, relative_pose
from planner_service.demo.metrics import aggregate, constant_velocity
from planner_service.demo.runner import ModelRunner
from planner_service.demo.tracker import tracker
from planner_service.demo.world import FRAME_DT, SUBSTEPS, Episode, World, expert_future

log = logging.getLogger(__name__)

LANE_KEEP_M = 0.75
LANE_CHANGE_S = 10.0  # a commanded lane change counts as completed when the target lane is reached this soon
WRONG_WAY_M = 1.0


def expert_plan(world: World, ticks: int = 12) -> np.ndarray:
    """(ticks, 3) the clean expert's own next poses from the world's state, in the current rear-axle frame."""
    e = world.ego
    return relative_pose((e.x, e.y, e.heading), np.array([f.ego for f in expert_future(world, ticks)]))


def plan_poses(policy: str, runner: ModelRunner | None, world: World, mosaics: list, frames: list, seed: int,
               tick: int, cfg, state_only=None) -> np.ndarray | None:
    """The (12, 3) plan of `policy` at the latest recorded tick (None: the expert drives itself)."""
    if policy == "expert_plans":
        return expert_plan(world, cfg.action_tokens)
    ego = np.stack([ego_state(x) for x in frames[-cfg.history:]])
    if policy == "model":
        z = runner.encode(np.stack(mosaics[-cfg.history:])[None])
        return runner.sample(ego[None], z, [seed * 1000 + tick], [cfg.num_steps])[cfg.num_steps][0]
    if policy in ("constant_velocity", "constant_velocity_yaw_rate"):
        return constant_velocity(ego[-1], runner.planner.times if runner else np.arange(1, 13) * 0.5,
                                 yaw_rate=policy == "constant_velocity_yaw_rate")
    if policy == "state_only":
        return state_only.plan(ego[None])[0]
    return None


def drive_episode(policy: str, seed: int, cfg, ticks: int, runner: ModelRunner | None = None,
                  horizon: int = 0, image_path: str = "service", state_only=None) -> tuple[dict, Episode, list]:
    """One closed-loop episode: `cfg.history` ticks of the expert, then `policy` plans every tick and the
    tracker follows the plan, until `ticks` ticks or the first collision or off-road event.

    Returns (the episode's record, the recorded Episode, the rendered mosaics (model only)). With `horizon` > 0
    the Episode also holds the clean expert's `horizon` ticks ahead of every recorded tick (`futures`): the
    states this policy visits, labelled with the expert's recovery from each (the data of a DAgger round).
    `image_path`: how the model's mosaics are made (`cameras.Mosaics`)."""
    render = Mosaics(cfg, image_path)
    w = World(seed)
    scene = Scene(w.road)
    ep = Episode(seed, w.road, [], futures=[] if horizon else None)

    def record(frame):  # the world's current tick, with the expert's future from it (on a copy)
        ep.frames.append(frame)
        if horizon:
            ep.futures.append(expert_future(w, horizon))

    record(w.frame())
    for _ in range(cfg.history - 1):
        record(w.advance())
    frames = ep.frames
    mosaics = [render(f, scene) for f in frames] if policy == "model" else []
    s_start = w.ego.s
    collided = off = wrong_way = False
    kept = done = 0
    start_lane, target = int(w.road.lane_of(w.ego.d)), w.route.lane
    command_t = completed_t = None
    for tick in range(ticks):
        poses = plan_poses(policy, runner, w, mosaics, frames, seed, tick, cfg, state_only)
        d_before = w.ego.d
        for _ in range(SUBSTEPS):
            w.step(None if poses is None else tracker(poses, w.ego.v))
            collided |= w.collision()
            off |= w.off_road()
            if collided or off:
                break
        record(w.frame())
        if policy == "model":
            mosaics.append(render(frames[-1], scene))
        done = tick + 1
        lane_err = abs(w.ego.d - float(w.road.lane_offset(w.road.lane_of(w.ego.d))))
        commanded = frames[-1].command in ("left", "right") and target is not None
        closer = commanded and (abs(d_before - float(w.road.lane_offset(target)))
                                - abs(w.ego.d - float(w.road.lane_offset(target)))) >= 0.1
        kept += int(lane_err < LANE_KEEP_M or closer)
        if commanded:
            command_t = frames[-1].t if command_t is None else command_t
            sign = 1.0 if target > start_lane else -1.0
            wrong_way |= sign * (w.ego.d - float(w.road.lane_offset(start_lane))) < -WRONG_WAY_M
        if w.route_done and completed_t is None and command_t is not None:
            completed_t = frames[-1].t
        if collided or off:
            break
    in_time = completed_t is not None and completed_t - command_t <= LANE_CHANGE_S
    result = {"seed": seed, "collision": bool(collided), "off_road": bool(off), "ticks": done,
              "lane_keeping": kept / ticks, "progress_m": round(w.ego.s - s_start, 2),
              "lane_change_commanded": command_t is not None, "lane_change_completed": bool(in_time),
              "wrong_way": bool(wrong_way)}
    return result, ep, mosaics


def closed_loop(policy, seeds: list[int], cfg, seconds: float = 20.0, runner: ModelRunner | None = None,
                expert_progress: dict | None = None, deadline: float | None = None, image_path: str = "service",
                state_only=None, expert_completed: dict | None = None) -> dict:
    """Drive each seed's world with `policy` in {"model", "expert", "expert_plans", "constant_velocity",
    "constant_velocity_yaw_rate", "state_only" (with `state_only`, a `StateOnlyPlanner`)} (the expert's plans:
    its own 12 next poses through the tracker, the check that the tracker can follow a right plan); per-episode
    records. `expert_completed` ({seed: the expert completed its commanded change}) makes the aggregate's
    completion rate count only the episodes where the expert completes one."""
    ticks = round(seconds / FRAME_DT)
    episodes = []
    t0 = time.time()
    for seed in seeds:
        if deadline is not None and time.time() > deadline:  # out of wall-clock: report the episodes done
            log.warning("closed loop (%s): time limit reached after %d of %d episodes", policy, len(episodes),
                        len(seeds))
            break
        episodes.append(drive_episode(policy, seed, cfg, ticks, runner, image_path=image_path, state_only=state_only)[0])
    for e in episodes:
        ref = (expert_progress or {}).get(e["seed"])
        e["progress"] = min(1.0, e["progress_m"] / ref) if ref else 1.0
        e["score"] = episode_score(e, expert_completed)
    return aggregate(episodes, time.time() - t0, expert_completed)


def episode_score(e: dict, expert_completed: dict | None = None) -> float:
    """NC x DAC x (5 EP + 2 LK + 5 CF) / 12 of an episode record. CF, the command followed: 1 without a commanded
    change or where the expert does not complete it in time either (`expert_completed` {seed: bool}), else 1 if
    the change was completed in time and never the wrong way."""
    nc, dac = float(not e["collision"]), float(not e["off_road"])
    expert_could = expert_completed is None or expert_completed.get(e["seed"], True)
    cf = float(not e["lane_change_commanded"] or not expert_could
               or (e["lane_change_completed"] and not e["wrong_way"]))
    return nc * dac * (5 * e["progress"] + 2 * e["lane_keeping"] + 5 * cf) / 12


def model_episodes(ckpt: str, seeds: list[int], seconds: float, expert_progress: dict,
                   deadline: float | None, image_path: str = "service") -> list[dict]:
    """A worker's share of the model's closed-loop episodes (one thread)."""
    torch.set_num_threads(1)
    runner = ModelRunner(ckpt)
    return closed_loop("model", seeds, runner.cfg, seconds, runner, expert_progress, deadline,
                       image_path)["per_episode"]

