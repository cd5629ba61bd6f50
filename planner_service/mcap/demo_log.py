"""`planner-service make-demo-log`: a demo-world drive written as a vehicle would record it, to try `replay`.

The expert drives world `seed` for `seconds`; per 2 Hz tick the six cameras (the rig of
`planner_service.demo.cameras`, JPEG, 1920x1080 by default like `drive`) and the ego state are written on the
default topics of `planner_service.mcap.topics`, on the world's clock (t = 0 at the start). Nothing else: no
plan, no scene, no ground truth. The first history - 1 ticks are those `drive` posts for the same seed (the
expert drives them in both), with the same images, ego states and timestamps.
"""

from __future__ import annotations

from pathlib import Path

from planner_service.demo.cameras import Scene, jpeg_views, rig
from planner_service.demo.drive import ego_state_json
from planner_service.demo.world import FRAME_DT, World
from planner_service.mcap.logio import LogWriter, ns
from planner_service.mcap.record import write_vehicle_tick


def make_demo_log(out: str | Path, seconds: float = 20.0, seed: int = 3_000_000, width: int = 1920,
                  height: int = 1080, quality: int = 90) -> int:
    """Writes the log; returns the number of ticks."""
    world = World(seed)
    scene, cams = Scene(world.road), rig(width, height)
    ticks = max(1, round(seconds / FRAME_DT))
    with LogWriter(out) as writer:
        writer.add_metadata("demo-world", {"seed": str(seed), "seconds": f"{seconds:g}",
                                           "image_size": f"{width}x{height}"})
        for tick in range(ticks):
            f = world.frame() if tick == 0 else world.advance()
            write_vehicle_tick(writer, ns(round(f.t, 3)), jpeg_views(f, scene, cams, quality), ego_state_json(f))
    return ticks
