"""The demo world's traffic: some vehicles change lanes, some do not yield to an ego cutting in, and the expert
still drives without a collision."""

from __future__ import annotations

from planner_service.demo.data import split_seeds
from planner_service.demo.world import World


def test_some_vehicles_change_lanes_some_do_not_yield_and_the_expert_stays_safe():
    changed = non_yielding = cars = 0
    for seed in split_seeds("validation_closed", 12):
        w = World(seed)
        movers = [c for c in w.cars if c.target is not None]
        cars, non_yielding = cars + len(w.cars), non_yielding + sum(not c.yields for c in w.cars)
        for _ in range(23 * 10):  # 23 s at 10 Hz: the history and a closed-loop episode
            w.step()
            assert not w.collision() and not w.off_road(), (seed, w.t)
        changed += sum(c.target is None for c in movers)
    assert changed >= 5 and 0.1 < non_yielding / cars < 0.5


def test_a_non_yielding_vehicle_brakes_only_once_the_ego_is_in_its_path():
    """An ego 1.2 m into a vehicle's lane ahead of it (cutting in): a yielding vehicle brakes, one that does not
    yield keeps its speed until the ego is within 0.5 m of its line."""
    speeds = {}
    for yields in (True, False):
        w = World(split_seeds("validation_closed", 1)[0])
        car, e = w.cars[0], w.ego
        w.cars = [car]
        car.lane, car.d, car.target, car.yields = 0, float(w.road.lane_offset(0)), None, yields
        car.s, car.v, car.v_des = e.s - 14.0, e.v + 3.0, e.v + 5.0
        x, y, th = w.road.to_world(e.s, car.d + 1.2)
        e.x, e.y, e.heading = float(x), float(y), float(th)
        w.step((0.0, 0.0))
        speeds[yields] = car.v
    assert speeds[True] < speeds[False] - 0.2 and speeds[False] >= w.ego.v + 3.0
