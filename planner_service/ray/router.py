"""Ray Serve request router: a streaming vehicle sticks to one replica, everything else goes to the least loaded.

Runs inside Ray Serve's HTTP proxy (and any deployment handle), so it imports neither torch nor the app.

- `/v1/vehicles/{vehicle_id}...` (streaming plans and DELETE): rendezvous hashing. Each live replica scores
  blake2b(vehicle_id, replica unique id); the vehicle's owner is the highest score. The vehicle stays there while
  that replica lives; when it dies, is drained or scaled away only its own vehicles move (each to its next best
  score), and when a replica joins it takes the vehicles it now outscores for (about 1/N of them). A moved vehicle
  starts a new history on its new replica and that answer says `history_reset: true` (back within
  `session_max_gap_s` on a replica that still holds its history, it continues that one, the frames in between
  skipped as lost frames are). Affinity is strict: when the owner is at `max_ongoing_requests` the request waits
  for a slot there (with backoff) rather than start a second history elsewhere; the replica's own queue limit and
  deadlines answer overload with 503.
- Any other path (`/v1/plan`, `/v2/...`, `/metrics`): the replica with the fewest ongoing requests (Ray's
  queue-length cache, probing replicas whose entry is stale), ties broken at random.

The hash is stable across processes (not Python's salted `hash`), so every proxy of a cluster agrees.
The path is read from the proxy's request argument (the pickled ASGI scope Ray sends to the replica).
"""

from __future__ import annotations

import hashlib
import pickle
import random
import re

from ray.serve.request_router import PendingRequest, RequestRouter, RunningReplica

_VEHICLE_PATH = re.compile(r"^/v1/vehicles/([^/]+)")


def vehicle_id(path: str) -> str | None:
    """The vehicle id of a streaming route's path, else None."""
    match = _VEHICLE_PATH.match(path)
    return match.group(1) if match else None


def rendezvous_rank(key: str, replica_ids: list[str]) -> list[str]:
    """`replica_ids` best first for `key` (highest random weight). Removing a replica moves only its own keys."""
    def score(rid: str) -> bytes:
        return hashlib.blake2b(f"{key}\x00{rid}".encode(), digest_size=8).digest()

    return sorted(replica_ids, key=score, reverse=True)


def request_path(pending: PendingRequest | None) -> str | None:
    """The HTTP path of a request the proxy routes (None for handle calls that are not HTTP)."""
    if pending is None or not pending.args or not isinstance(pending.args[0], bytes):
        return None
    try:
        scope = pickle.loads(pending.args[0]).asgi_scope
    except Exception:  # noqa: BLE001 - not an HTTP request: route it as stateless
        return None
    return scope.get("path") if isinstance(scope, dict) else None


class VehicleAffinityRouter(RequestRouter):
    """Streaming vehicles by rendezvous hash over the live replicas; the rest to the least loaded."""

    async def choose_replicas(self, candidate_replicas: list[RunningReplica],
                              pending_request: PendingRequest | None = None) -> list[list[RunningReplica]]:
        if not candidate_replicas:
            return []
        if pending_request is not None:
            pending_request.routing_context.should_backoff = True  # back off between rounds, never spin
        path = request_path(pending_request)
        vid = vehicle_id(path) if path else None
        if vid is None:  # one round of all of them: the lowest queue length wins, ties at random
            return [random.sample(candidate_replicas, len(candidate_replicas))]
        by_id = {r.replica_id.unique_id: r for r in candidate_replicas}
        return [[by_id[rendezvous_rank(vid, list(by_id))[0]]]]
