"""Ray Serve request router: a streaming vehicle stays with its session's replica, the rest go to the least loaded.

Runs inside Ray Serve's HTTP proxy (and any deployment handle), so it imports neither torch nor the app.

- `/v1/vehicles/{vehicle_id}...` (streaming plans and DELETE): the replica that holds the vehicle's session
  first. A vehicle this router has not seen, or not within `session_ttl_s` (the replicas' own idle time after
  which they forget a session), goes to its rendezvous owner: each live replica scores blake2b(vehicle_id,
  replica unique id) and the highest wins, so every proxy of a cluster places it alike. After that it stays on
  that replica while the replica lives, even when one joins that it would now score higher for: a move costs its
  history. When its replica dies, drains or is scaled away it moves once, to its best live replica, and that
  answer says `history_reset: true`; the replacement replica that comes up later takes new vehicles, not it.
  Affinity is strict: when the replica is at `max_ongoing_requests` the request waits for a slot there (with
  backoff) rather than start a second history elsewhere; the replica's own queue limit and deadlines answer
  overload with 503.
- Any other path (`/v1/plan`, `/v2/...`, `/metrics`): the replica with the fewest ongoing requests (Ray's
  queue-length cache, probing replicas whose entry is stale), ties broken at random.

The hash is stable across processes (not Python's salted `hash`). Where a vehicle lives is each proxy's own
memory (bounded: the `MAX_VEHICLES` most recent): a vehicle whose ticks reach one proxy (one HTTP endpoint per
cluster, as the manifests deploy) follows its session; a proxy that restarts places vehicles by rendezvous again.
The path is read from the proxy's request argument (the pickled ASGI scope Ray sends to the replica).
"""

from __future__ import annotations

import hashlib
import pickle
import random
import re
import time
from collections import OrderedDict

from ray.serve.request_router import PendingRequest, RequestRouter, RunningReplica

_VEHICLE_PATH = re.compile(r"^/v1/vehicles/([^/]+)")
MAX_VEHICLES = 100_000  # vehicles whose replica a proxy remembers (about 100 B each)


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


class SessionPlaces:
    """vehicle id -> the replica that holds its session, forgotten after `ttl_s` idle; the oldest beyond
    `max_vehicles` go first."""

    def __init__(self, ttl_s: float = 30.0, max_vehicles: int = MAX_VEHICLES, clock=time.monotonic):
        self.ttl_s, self.max_vehicles, self.clock = ttl_s, max_vehicles, clock
        self._places: OrderedDict[str, tuple[str, float]] = OrderedDict()  # least recently used first

    def place(self, vid: str, live: list[str]) -> str:
        """The replica for `vid` among the `live` replica ids: where its session is, while that one lives and the
        session is fresh; else its rendezvous owner, remembered."""
        now = self.clock()
        held = self._places.pop(vid, None)
        replica = held[0] if held and held[0] in live and now - held[1] <= self.ttl_s else rendezvous_rank(vid, live)[0]
        self._places[vid] = (replica, now)
        while len(self._places) > self.max_vehicles:
            self._places.popitem(last=False)
        return replica


class VehicleAffinityRouter(RequestRouter):
    """Streaming vehicles to the replica that holds their session (rendezvous hash for new ones); the rest to the
    least loaded."""

    def initialize_state(self, session_ttl_s: float = 30.0, **kwargs):
        self.places = SessionPlaces(session_ttl_s)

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
        return [[by_id[self.places.place(vid, list(by_id))]]]
