"""MCAP in and out: replay a vehicle's log through the streaming API (`replay`), record a demo drive
(`record`), write a demo-world log a vehicle would record (`demo_log`). The topic names and schemas they agree
on are `topics`; reading and writing go through the `mcap` library and Foxglove's published protobuf schemas
(the `mcap` extra), imported only by the modules that read or write.
"""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path


def open_recorder(mcap: str | Path | None, index: int, episodes: int):
    """The DriveRecorder (a context manager) of episode `index` of `episodes` into `mcap`, or a context holding
    None when no file is asked for; the mcap libraries are imported only when one is."""
    if not mcap:
        return nullcontext(None)
    from planner_service.mcap.record import DriveRecorder, episode_path

    return DriveRecorder(episode_path(mcap, index, episodes))
