"""The demo world: a procedural road, traffic, and the expert ego driver, simulated at 10 Hz, recorded at 2 Hz.

Road (`planner_service.demo.road`): a seeded procedural centreline of straights, arcs and S-curves with 2 or 3
lanes; Frenet coordinates (s along the centreline, d to the left of it) place every vehicle.

Traffic: other vehicles follow their leader with IDM (the ego counts as a leader). Some change lanes once, at a
seeded time, when the target lane is free around them and the ego is not near it (`TRAFFIC_LANE_CHANGE_SHARE`,
1 m/s sideways); some do not yield (`NON_YIELDING_SHARE`): they brake for the ego only once it is in their path
(within 0.5 m of their line), not when it is half across, so cutting into an occupied gap ends in a collision. Both
are drawn from their own generator (`[seed, 5]`), so the rest of a seed's world is unchanged.

Expert: lane keeping (road curvature feed-forward plus lateral and heading error feedback) on a lateral reference that moves towards the target lane's centre at a bounded rate;
speed from IDM towards min(desired speed, curve speed) behind the leader in the current or target lane; a
lane change on a `left`/`right` route command only when the target lane is free beside and behind (a gap
the side and rear cameras show). The command is derived from the route (the lane the route wants, as NAVSIM
derives its command from the route): `left`/`right` while the route's lane differs from the ego's, otherwise
`straight`.

Data: the expert as it drives (`expert_episode`), or disturbed (`perturbed_episode`): pulses added to its controls
push the ego off the lane centre as a tracker following a model's plan does, and every tick is labelled with the
clean expert's own next ticks from that state (`expert_future`, on a copy of the world): the recovery a planner
must learn, which only the cameras can tell it is needed (the ego state does not hold the lane offset).

Everything is seeded (`numpy.random.default_rng(seed)`) and deterministic. The world does not know cameras,
the model or torch.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from planner_service.demo.road import LANE_WIDTH, Road, random_road

CAR_LENGTH, CAR_WIDTH, CAR_HEIGHT = 4.6, 1.9, 1.5
REAR_OVERHANG = 1.0  # rear axle to rear bumper; front bumper at CAR_LENGTH - REAR_OVERHANG
SIM_DT = 0.1  # physics step
FRAME_DT = 0.5  # recording period (2 Hz)
SUBSTEPS = round(FRAME_DT / SIM_DT)
COMMANDS = ("left", "straight", "right", "unknown")  # the one-hot order of the ego state
LAT_ACCEL_MAX = 2.0  # m/s^2: the expert's curve speed
REF_LEAD_M = 1.0  # under a tracker, the expert's lateral reference stays this close to the ego
TRAFFIC_LANE_CHANGE_SHARE = 0.3  # of the other vehicles, those that change lanes once
NON_YIELDING_SHARE = 0.3  # of the other vehicles, those that do not brake for an ego cutting in
TRAFFIC_LATERAL_MPS = 1.0
A_MIN, A_MAX = -5.0, 2.0  # expert acceleration bounds
TRAFFIC_COLORS = [(200, 40, 40), (40, 80, 200), (230, 230, 230), (30, 30, 30), (220, 180, 30), (60, 160, 70),
                  (150, 150, 160), (120, 60, 150)]  # RGB; the ego is drawn in none of them


@dataclass
class Car:
    """Another vehicle: Frenet position of its rear axle, speed, desired speed, lane; whether it yields to an ego
    cutting in, and the lane change it makes (to `target` from time `change_at`, once there is room)."""

    s: float
    lane: int
    v: float
    v_des: float
    color: tuple[int, int, int]
    d: float = 0.0
    yields: bool = True
    target: int | None = None
    change_at: float = math.inf
    changing: bool = False


@dataclass
class Ego:
    """The ego's rear-axle pose in the world, speed, acceleration, path curvature, Frenet position."""

    x: float
    y: float
    heading: float
    v: float
    a: float = 0.0
    kappa: float = 0.0
    s: float = 0.0
    d: float = 0.0


@dataclass
class Frame:
    """What one 2 Hz tick records: the ego's pose and state, the route command, the other vehicles' poses."""

    t: float
    ego: tuple[float, float, float]  # world x, y, heading (rear axle)
    v: float
    a: float
    kappa: float
    s: float
    d: float
    command: str
    cars: np.ndarray  # (N, 3) world x, y, heading of the other vehicles' rear axles
    colors: np.ndarray  # (N, 3) uint8 RGB


def idm(v: float, v0: float, gap: float | None, dv: float, a_max: float = 1.5, b: float = 2.5,
        s0: float = 4.0, headway: float = 1.5) -> float:
    """Intelligent driver model acceleration; gap bumper to bumper (None: free road); dv = v - v_lead."""
    free = 1 - (v / max(v0, 0.1)) ** 4
    if gap is None:
        return a_max * free
    s_star = s0 + max(0.0, v * headway + v * dv / (2 * math.sqrt(a_max * b)))
    return a_max * (free - (s_star / max(gap, 0.1)) ** 2)


@dataclass
class Route:
    """The route's wish: from time t_change on, be in `lane` (None: keep the lane)."""

    t_change: float = math.inf
    lane: int | None = None


class World:
    """One episode: road, traffic, ego, route. `step(controls=None)` advances one 0.1 s physics step with the
    expert in control, or with the given (curvature, acceleration) of a tracker; `advance` one 2 Hz tick."""

    def __init__(self, seed: int, lane_change_prob: float = 0.5, slow_leader: bool = False,
                 lively_traffic: bool = True):
        rng = np.random.default_rng(seed)
        self.seed = seed
        self.road = random_road(rng)
        r = self.road
        self.t = 0.0
        lane = int(rng.integers(0, r.lanes))
        self.v_des = float(rng.uniform(6.0, 14.0))
        s0 = 40.0
        x, y, th = r.to_world(s0, r.lane_offset(lane))
        self.ego = Ego(float(x), float(y), float(th), v=float(self.v_des * rng.uniform(0.7, 1.0)), s=s0,
                       d=float(r.lane_offset(lane)))
        self.ego_lane = lane  # the lane the expert is driving towards
        self.d_ref = float(r.lane_offset(lane))  # lateral reference (moves towards the target lane)
        self.route = Route()
        if r.lanes > 1 and rng.random() < lane_change_prob:
            options = [lane + o for o in (-1, 1) if 0 <= lane + o < r.lanes]
            self.route = Route(t_change=float(rng.uniform(1.0, 10.0)), lane=int(rng.choice(options)))
        self.cars: list[Car] = []
        palette = TRAFFIC_COLORS
        n = int(rng.integers(2, 4 + 2 * r.lanes))
        for _ in range(60):
            if len(self.cars) >= n:
                break
            c_lane = int(rng.integers(0, r.lanes))
            c_s = float(rng.uniform(s0 - 50, s0 + 120))
            if c_lane == lane and abs(c_s - s0) < 15:
                continue
            if any(c.lane == c_lane and abs(c.s - c_s) < 14 for c in self.cars):
                continue
            v_des = float(rng.uniform(5.0, 15.0))
            color = palette[int(rng.integers(0, len(palette)))]
            self.cars.append(Car(c_s, c_lane, v_des * float(rng.uniform(0.8, 1.0)), v_des, color,
                                 float(r.lane_offset(c_lane))))
        if self.route.lane is not None and rng.random() < 0.6:
            # A vehicle in the target lane near the ego: the change must wait until it has passed or fallen back.
            c_s = s0 + float(rng.uniform(-18.0, 4.0))
            if not any(c.lane == self.route.lane and abs(c.s - c_s) < 14 for c in self.cars):
                v = self.ego.v + float(rng.uniform(-2.0, 3.0))
                self.cars.append(Car(c_s, self.route.lane, max(v, 3.0), max(v, 3.0) + 1.0,
                                     palette[int(rng.integers(0, len(palette)))],
                                     float(r.lane_offset(self.route.lane))))
        if slow_leader:
            self._add_slow_leader(np.random.default_rng([seed, 3]), lane, s0, palette)
        if lively_traffic:
            self._traffic_behaviour(np.random.default_rng([seed, 5]))
        self.lane_change_started: float | None = None
        self.route_done = False

    def _add_slow_leader(self, rng: np.random.Generator, lane: int, s0: float, palette: list) -> None:
        """A vehicle 25-55 m ahead in the ego's lane at 35-70% of its speed, keeping that speed: the ego must
        close up and brake behind it (a following scene; the default world has one within 30 m in ~13% of its
        ticks). Its own generator, so the rest of the seed's world is unchanged; other vehicles in the lane
        within 14 m of it are removed."""
        c_s = s0 + float(rng.uniform(25.0, 55.0))
        v = max(2.0, self.ego.v * float(rng.uniform(0.35, 0.7)))
        self.cars = [c for c in self.cars if not (c.lane == lane and abs(c.s - c_s) < 14)]
        self.cars.append(Car(c_s, lane, v, v, palette[int(rng.integers(0, len(palette)))],
                             float(self.road.lane_offset(lane))))

    def _traffic_behaviour(self, rng: np.random.Generator) -> None:
        """Which vehicles do not yield, and which change lanes when (each vehicle draws the same three numbers)."""
        for c in self.cars:
            no_yield, change, when = rng.random(), rng.random(), float(rng.uniform(2.0, 16.0))
            c.yields = bool(no_yield >= NON_YIELDING_SHARE)
            options = [c.lane + o for o in (-1, 1) if 0 <= c.lane + o < self.road.lanes]
            if options and change < TRAFFIC_LANE_CHANGE_SHARE:
                c.target, c.change_at = options[int(when * 1000) % len(options)], when

    def _room_to_change(self, c: Car) -> bool:
        """A vehicle's target lane is free 15 m around it, and the ego is neither near that lane within 25 m nor
        changing into it."""
        off = float(self.road.lane_offset(c.target))
        for o in self.cars:
            if o is not c and abs(o.d - off) < 0.75 * LANE_WIDTH and abs(o.s - c.s) < 15.0:
                return False
        e = self.ego
        near_lane = abs(e.d - off) < LANE_WIDTH or self.ego_lane == c.target
        return not (near_lane and abs(e.s - c.s) < 25.0)

    # -- queries ---------------------------------------------------------------------------------------
    def command(self) -> str:
        """The route's command: left/right while the route wants another lane than the ego's, else straight."""
        if self.route.lane is None or self.t < self.route.t_change or self.route_done:
            return "straight"
        here = int(self.road.lane_of(self.ego.d))
        if self.route.lane == here and abs(self.ego.d - self.road.lane_offset(here)) < 0.5:
            self.route_done = True  # the route's lane is reached: the command goes back to straight for good
            return "straight"
        if self.route.lane == here:  # still settling into the lane
            return "left" if self.road.lane_offset(self.route.lane) > self.ego.d else "right"
        return "left" if self.route.lane > here else "right"

    def lane_free(self, lane: int) -> bool:
        """No vehicle in `lane` from 10 m + 3 s of closing speed behind to 8 m ahead of the ego's bumpers."""
        e = self.ego
        off = float(self.road.lane_offset(lane))
        for c in self.cars:
            if abs(c.d - off) >= 0.75 * LANE_WIDTH:  # a vehicle changing lanes is in both
                continue
            ds = c.s - e.s
            behind = max(10.0, 10.0 + 3.0 * (c.v - e.v))
            if -CAR_LENGTH - behind < ds < CAR_LENGTH + 8.0:
                return False
        return True

    def leader(self, s: float, d_lo: float, d_hi: float, exclude=None) -> tuple[float | None, float]:
        """Gap (bumper to bumper) and speed of the nearest vehicle ahead overlapping lateral band [d_lo, d_hi]."""
        best, v_lead = None, 0.0
        for c in self.cars:
            if c is exclude:
                continue
            if c.d + CAR_WIDTH / 2 + 0.3 < d_lo or c.d - CAR_WIDTH / 2 - 0.3 > d_hi:
                continue
            gap = c.s - s - CAR_LENGTH
            if c.s > s and (best is None or gap < best):
                best, v_lead = gap, c.v
        return best, v_lead

    def expert_controls(self) -> tuple[float, float]:
        """(path curvature, acceleration) of the expert now."""
        r, e = self.road, self.ego
        target = self._reference()
        # lane keeping: curvature feed-forward of the road plus a critically damped feedback on the lateral
        # error (to d_ref) and the heading error, over a preview length that grows with speed
        _, _, th_road = r.to_world(e.s, 0.0)
        e_head = math.atan2(math.sin(e.heading - float(th_road)), math.cos(e.heading - float(th_road)))
        preview = float(np.clip(0.6 * e.v + 4.0, 5.0, 14.0))
        k_road = float(r.curvature_at(e.s))
        kappa = k_road / max(1 - k_road * e.d, 0.5) - 1.8 * e_head / preview - (e.d - self.d_ref) / preview ** 2
        # speed: desired, limited by the curvature ahead, IDM behind the leader in the band we occupy/enter
        ahead = r.curvature_at(e.s + np.arange(0.0, 40.0, 2.0))
        v_curve = math.sqrt(LAT_ACCEL_MAX / max(float(np.abs(ahead).max()), 1e-4))
        v0 = min(self.v_des, v_curve)
        lo = min(e.d, target) - CAR_WIDTH / 2
        hi = max(e.d, target) + CAR_WIDTH / 2
        gap, v_lead = self.leader(e.s, lo, hi)
        a = idm(e.v, v0, gap, e.v - v_lead)
        return kappa, float(np.clip(a, A_MIN, A_MAX))

    def _reference(self) -> float:
        """One step of the expert's lane choice and lateral reference; the target lane's offset."""
        cmd_lane = self.route.lane if (self.route.lane is not None and self.t >= self.route.t_change) else None
        if cmd_lane is not None and cmd_lane != self.ego_lane and self.lane_free(cmd_lane):
            self.ego_lane = cmd_lane
            self.lane_change_started = self.t
        target = float(self.road.lane_offset(self.ego_lane))
        step = 1.0 * SIM_DT  # lateral reference moves at 1 m/s: a lane change takes about 3.5 s
        self.d_ref += float(np.clip(target - self.d_ref, -step, step))
        return target

    # -- dynamics --------------------------------------------------------------------------------------
    def step(self, controls: tuple[float, float] | None = None) -> None:
        """One physics step: the ego by (curvature, acceleration) from `controls` or the expert; then traffic."""
        kappa, a = controls if controls is not None else self.expert_controls()
        e = self.ego
        kappa = float(np.clip(kappa, -0.25, 0.25))
        v_new = max(0.0, e.v + a * SIM_DT)
        a = (v_new - e.v) / SIM_DT
        dist = 0.5 * (e.v + v_new) * SIM_DT
        # exact arc of constant curvature
        th0, th1 = e.heading, e.heading + kappa * dist
        if abs(kappa) < 1e-9:
            e.x += dist * math.cos(th0)
            e.y += dist * math.sin(th0)
        else:
            e.x += (math.sin(th1) - math.sin(th0)) / kappa
            e.y += (math.cos(th0) - math.cos(th1)) / kappa
        e.heading = math.atan2(math.sin(th1), math.cos(th1))
        e.v, e.a, e.kappa = v_new, a, kappa
        e.s, e.d = self.road.to_frenet(e.x, e.y, e.s)
        if controls is not None:
            self._follow_driver()
        # traffic: IDM in lane, the ego as a possible leader
        for c in self.cars:
            gap, v_lead = self.leader(c.s, c.d - 0.5, c.d + 0.5, exclude=c)
            if abs(e.d - c.d) < (CAR_WIDTH if c.yields else 0.5) and e.s > c.s:
                g = e.s - c.s - CAR_LENGTH
                if gap is None or g < gap:
                    gap, v_lead = g, e.v
            acc = float(np.clip(idm(c.v, c.v_des, gap, c.v - v_lead), -6.0, 2.0))
            v_new = max(0.0, c.v + acc * SIM_DT)
            c.s += 0.5 * (c.v + v_new) * SIM_DT
            c.v = v_new
            if c.target is not None and self.t >= c.change_at:
                c.changing = c.changing or self._room_to_change(c)
                if c.changing:
                    off = float(self.road.lane_offset(c.target))
                    c.d += float(np.clip(off - c.d, -TRAFFIC_LATERAL_MPS * SIM_DT, TRAFFIC_LATERAL_MPS * SIM_DT))
                    if abs(c.d - off) < 1e-6:
                        c.lane, c.target, c.changing = c.target, None, False
        self.t += SIM_DT

    def _follow_driver(self) -> None:
        """Under a tracker's controls, the expert's own state goes on as if it drove (its lane choice and lateral
        reference step as in `expert_controls`) but stays with the ego: the reference at most `REF_LEAD_M` from
        it, the lane it drives towards the ego's own once the ego is in another lane than the route's target.
        So the expert's future from here (`expert_future`: labels, the expert's plans) starts where the ego is."""
        e = self.ego
        here = int(self.road.lane_of(e.d))
        if self.ego_lane != here and here != self.route.lane and abs(e.d - self.road.lane_offset(here)) < 0.5:
            self.ego_lane = here
        self._reference()
        self.d_ref = float(np.clip(self.d_ref, e.d - REF_LEAD_M, e.d + REF_LEAD_M))

    def frame(self) -> Frame:
        r, e = self.road, self.ego
        if self.cars:
            s = np.array([c.s for c in self.cars])
            d = np.array([c.d for c in self.cars])
            x, y, th = r.to_world(s, d)
            cars = np.stack([x, y, th], -1)
            colors = np.array([c.color for c in self.cars], dtype=np.uint8)
        else:
            cars, colors = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        return Frame(t=round(self.t, 6), ego=(e.x, e.y, e.heading), v=e.v, a=e.a, kappa=e.kappa, s=e.s, d=e.d,
                     command=self.command(), cars=cars, colors=colors)

    def advance(self, controls_fn=None) -> Frame:
        """One 2 Hz tick (5 physics steps); controls_fn(world) -> (curvature, acceleration) or None (expert)."""
        for _ in range(SUBSTEPS):
            self.step(controls_fn(self) if controls_fn is not None else None)
        return self.frame()

    # -- safety checks ------------------------------------------------------------------------------------
    def ego_corners(self) -> np.ndarray:
        """(4, 2) world corners of the ego's footprint."""
        return footprint(self.ego.x, self.ego.y, self.ego.heading)

    def off_road(self) -> bool:
        """A footprint corner beyond the road edge (the curb)."""
        for cx, cy in self.ego_corners():
            _, d = self.road.to_frenet(float(cx), float(cy), self.ego.s)
            if abs(d) > self.road.half_width:
                return True
        return False

    def collision(self) -> bool:
        """The ego's footprint overlaps another vehicle's (separating axis test on the rectangles)."""
        mine = self.ego_corners()
        f = self.frame()
        for x, y, th in f.cars:
            if math.hypot(x - self.ego.x, y - self.ego.y) > 8.0:
                continue
            if rects_overlap(mine, footprint(x, y, th)):
                return True
        return False


def footprint(x: float, y: float, heading: float) -> np.ndarray:
    """(4, 2) corners of a car whose rear axle is at (x, y) with `heading`."""
    c, s = math.cos(heading), math.sin(heading)
    lx = np.array([-REAR_OVERHANG, CAR_LENGTH - REAR_OVERHANG, CAR_LENGTH - REAR_OVERHANG, -REAR_OVERHANG])
    ly = np.array([-CAR_WIDTH / 2, -CAR_WIDTH / 2, CAR_WIDTH / 2, CAR_WIDTH / 2])
    return np.stack([x + c * lx - s * ly, y + s * lx + c * ly], -1)


def rects_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    for poly in (a, b):
        for i in range(4):
            ex, ey = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-ey, ex])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


@dataclass
class Episode:
    """Recorded ticks; `futures[k]` (perturbed episodes): the expert's own next ticks from tick k's state."""

    seed: int
    road: Road
    frames: list[Frame] = field(default_factory=list)
    futures: list[list[Frame]] | None = None


def expert_episode(seed: int, frames: int, lane_change_prob: float = 0.5, slow_leader: bool = False) -> Episode:
    """The expert driving `frames` 2 Hz ticks from t = 0 (frame 0 is the start state)."""
    w = World(seed, lane_change_prob, slow_leader)
    ep = Episode(seed, w.road, [w.frame()])
    for _ in range(frames - 1):
        ep.frames.append(w.advance())
    return ep


@dataclass(frozen=True)
class Perturbation:
    """Disturbances added to the expert's controls while recording (the behaviour policy of the data): pulses
    of constant lateral acceleration and of acceleration, each lasting `pulse_s`, `gap_s` apart. The expert's
    feedback fights them, so the recorded ego drifts off the lane centre and back, as a tracker following a
    model's plan does; the labels are the expert's own futures from those states (`perturbed_episode`)."""

    lat_accel: float = 1.5  # m/s^2, the largest |v^2 kappa| of a steering pulse
    accel: float = 1.0  # m/s^2, the largest acceleration offset of a speed pulse
    pulse_s: tuple[float, float] = (0.5, 2.5)
    gap_s: tuple[float, float] = (0.5, 3.0)


class Disturbed:
    """controls_fn for `World.advance`: the expert's (curvature, acceleration) plus the current pulse."""

    def __init__(self, rng: np.random.Generator, p: Perturbation):
        self.rng, self.p = rng, p
        self.steps_left = int(rng.uniform(*p.gap_s) / SIM_DT)
        self.active = False
        self.lat, self.acc = 0.0, 0.0

    def __call__(self, world: World) -> tuple[float, float]:
        kappa, a = world.expert_controls()
        if self.steps_left <= 0:
            self.active = not self.active
            p = self.p
            self.steps_left = int(self.rng.uniform(*(p.pulse_s if self.active else p.gap_s)) / SIM_DT)
            self.lat = float(self.rng.uniform(-p.lat_accel, p.lat_accel)) if self.active else 0.0
            self.acc = float(self.rng.uniform(-p.accel, p.accel)) if self.active else 0.0
        self.steps_left -= 1
        v = max(world.ego.v, 3.0)
        return kappa + self.lat / (v * v), a + self.acc


def expert_future(world: World, ticks: int) -> list[Frame]:
    """The expert's next `ticks` 2 Hz ticks from the world's current state, on a copy (the world is untouched)."""
    fork = copy.deepcopy(world)
    return [fork.advance() for _ in range(ticks)]


def perturbed_episode(seed: int, frames: int, horizon: int, lane_change_prob: float = 0.5,
                      perturbation: Perturbation = Perturbation()) -> Episode:
    """`frames` ticks of the disturbed expert, with the clean expert's `horizon` ticks ahead of every tick."""
    w = World(seed, lane_change_prob)
    dist = Disturbed(np.random.default_rng([seed, 1]), perturbation)
    ep = Episode(seed, w.road, [w.frame()], futures=[expert_future(w, horizon)])
    for _ in range(frames - 1):
        ep.frames.append(w.advance(dist))
        ep.futures.append(expert_future(w, horizon))
    return ep
