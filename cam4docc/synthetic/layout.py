"""Procedural generation of one scene's world (``build_world``): the road, the ego drive, the
static structures and the agents. Deterministic for (seed, scene index, options).

Behaviours: vehicles drive in their lanes along the curved main road (so they turn with it),
some stop and start again; vehicles and bicycles park at the kerb; pedestrians walk or stand on
the sidewalks and some cross the road; cross-road traffic passes; trucks may tow trailers; a
construction zone (barriers, cones, a slow construction vehicle, a worker) sits beside the road.
No two agents (nor an agent and a structure, nor the ego) ever overlap: candidates that would are
rejected. With ``constant_velocity`` the road is straight and every speed is constant.
"""

from __future__ import annotations

import numpy as np

from cam4docc import geometry as geo
from cam4docc.synthetic.catalog import GMO_KINDS, KINDS, TERRAIN
from cam4docc.synthetic.world import Agent, RoadLayout, SceneWorld, Trajectory, WorldOptions

DT = 0.05  # s, trajectory sampling step
ROAD_HALF_WIDTH, SIDEWALK_WIDTH = 8.5, 3.0  # metres; four 3.5 m lanes plus two parking strips
LANES = ((-1.75, 1), (-5.25, 1), (1.75, -1), (5.25, -1))  # (lateral offset m, direction along s)
EGO_LATERAL = -1.75
EGO_BOX = (2.0, 5.0, 1.8)  # w, l, h metres, centred 1.4 m ahead of the ego origin (rear axle)
LOCATIONS = ("boston-seaport", "singapore-onenorth", "singapore-queenstown", "singapore-hollandvillage")


def _size(rng: np.random.Generator, kind: str) -> np.ndarray:
    spec = KINDS[kind]
    return np.asarray(spec.size) * np.clip(1 + spec.size_jitter * rng.standard_normal(3), 0.6, 1.6)


def _make_road(rng: np.random.Generator, length: float, straight: bool) -> RoadLayout:
    """Centreline from s = -160 m to ``length`` + 160 m: straights and arcs of 25-70 m radius."""
    step, s_min, s_max = 0.5, -160.0, length + 160.0
    s = np.arange(s_min, s_max + step, step)
    curvature = np.zeros_like(s)
    position = 10.0 + rng.uniform(0, 40)
    while not straight and position < s_max:
        radius, angle = rng.uniform(25, 70), rng.uniform(np.pi / 6, np.pi / 2)
        arc = radius * angle
        curvature[(s >= position) & (s < position + arc)] = rng.choice([-1, 1]) / radius
        position += arc + rng.uniform(40, 130)
    heading = rng.uniform(-np.pi, np.pi) + np.cumsum(curvature) * step
    heading -= heading[np.searchsorted(s, 0.0)] - rng.uniform(-np.pi, np.pi)
    x = np.cumsum(np.cos(heading)) * step
    y = np.cumsum(np.sin(heading)) * step
    origin = rng.uniform(300, 2000, 2) - np.array([x[np.searchsorted(s, 0.0)], y[np.searchsorted(s, 0.0)]])
    path = np.stack([s, x + origin[0], y + origin[1], heading], 1)
    cross = []
    position = rng.uniform(20, 90)
    while position < s_max - 20:
        index = np.searchsorted(s, position)
        if abs(curvature[max(index - 40, 0):index + 40]).max() == 0:  # crossings only on straights
            cross.append([path[index, 1], path[index, 2], heading[index] + np.pi / 2, 70.0, 5.0])
        position += rng.uniform(90, 180)
    return RoadLayout(path, step, ROAD_HALF_WIDTH, SIDEWALK_WIDTH, np.array(cross).reshape(-1, 5))


def _speed_profile(rng, times, cruise: float, constant: bool, stop_probability: float) -> np.ndarray:
    """Speed (m/s) at each time: cruising, and with ``stop_probability`` one stop of 1.5-6 s."""
    speed = np.full_like(times, cruise)
    if constant or rng.random() >= stop_probability or cruise == 0:
        return speed
    t_stop, hold = rng.uniform(times[0], times[-1]), rng.uniform(1.5, 6.0)
    braking = np.clip(cruise - 2.5 * (times - (t_stop - cruise / 2.5)), 0, cruise)
    starting = np.clip(1.5 * (times - t_stop - hold), 0, cruise)
    return np.where(times < t_stop + hold, braking, starting)


def _along_road(road: RoadLayout, times, s0: float, direction: int, speed: np.ndarray, lateral) -> Trajectory:
    """Follow the main road from arc length ``s0`` at ``speed`` (T,) m/s and lateral offset(s) m."""
    s = s0 + direction * np.concatenate([[0.0], np.cumsum(speed[:-1]) * DT])
    s -= np.interp(0.0, times, s - s0)  # so that s(t = 0) = s0
    xy, heading = road.pose_at(np.clip(s, road.path[0, 0], road.path[-1, 0]), lateral)
    yaw = np.unwrap(heading + (np.pi if direction < 0 else 0.0))
    return Trajectory(times, xy, yaw)


def _straight(times, start_xy, heading: float, speed: np.ndarray) -> Trajectory:
    """Straight-line motion from ``start_xy`` (at t = 0) along ``heading`` rad at ``speed`` (T,)."""
    distance = np.concatenate([[0.0], np.cumsum(speed[:-1]) * DT])
    distance -= np.interp(0.0, times, distance)
    direction = np.array([np.cos(heading), np.sin(heading)])
    return Trajectory(times, np.asarray(start_xy) + distance[:, None] * direction, np.full_like(times, heading))


class _Placer:
    """Accepts agents only if their footprints never overlap anything accepted before."""

    def __init__(self, world_statics: tuple[np.ndarray, np.ndarray, np.ndarray], ego: Trajectory, check_every: int):
        self.check = slice(None, None, check_every)
        self.static_centres, self.static_sizes, self.static_yaws = world_statics
        ego_xy, ego_yaw = ego.xy[self.check], ego.yaw[self.check]
        ego_centre = ego_xy + 1.4 * np.stack([np.cos(ego_yaw), np.sin(ego_yaw)], -1)
        self.centres, self.yaws = ego_centre[None], ego_yaw[None]  # K x T x 2, K x T
        self.sizes = np.array([EGO_BOX[:2]])  # K x 2
        self.agents: list[Agent] = []

    def _free(self, agent: Agent) -> bool:
        xy, yaw = agent.trajectory.xy[self.check], agent.trajectory.yaw[self.check]
        wl = agent.size[:2] * 1.1
        # Bounding circles first; the exact test only where they touch.
        reach = np.linalg.norm(wl) / 2 + np.linalg.norm(self.sizes, axis=1) / 2
        close = np.linalg.norm(self.centres - xy, axis=-1) < reach[:, None]
        if close.any():
            k, t = np.nonzero(close)
            if geo.boxes_overlap_bev(xy[t], wl, yaw[t], self.centres[k, t], self.sizes[k], self.yaws[k, t]).any():
                return False
        if len(self.static_yaws):
            reach = np.linalg.norm(wl) / 2 + np.linalg.norm(self.static_sizes[:, :2], axis=1) / 2
            distance = np.linalg.norm(self.static_centres[None, :, :2] - xy[:, None], axis=-1)
            t, k = np.nonzero(distance < reach)
            if len(t) and geo.boxes_overlap_bev(
                xy[t], wl, yaw[t], self.static_centres[k, :2], self.static_sizes[k, :2], self.static_yaws[k]
            ).any():
                return False
        return True

    def add(self, *agents: Agent) -> bool:
        """Add ``agents`` together (a truck and its trailer may touch each other)."""
        if not all(self._free(agent) for agent in agents):
            return False
        for agent in agents:
            self.centres = np.concatenate([self.centres, agent.trajectory.xy[self.check][None]])
            self.yaws = np.concatenate([self.yaws, agent.trajectory.yaw[self.check][None]])
            self.sizes = np.concatenate([self.sizes, agent.size[None, :2] * 1.1])
            self.agents.append(agent)
        return True


def _statics(
    rng, road: RoadLayout, opts: WorldOptions, zone: list
) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Buildings, trees, hedges and poles along both sides, plus the construction ``zone`` items."""
    kinds, centres, sizes, yaws = [], [], [], []

    def free(kind, xy, size, yaw, need_terrain) -> bool:
        corners = geo.box_corners([*xy, 0], size, geo.yaw_to_matrix(yaw))[::2, :2]
        probe = np.concatenate([corners, (corners + np.roll(corners, 1, 0)) / 2, [xy]])
        if need_terrain and np.any(road.classify(probe) != TERRAIN):
            return False
        if centres and geo.boxes_overlap_bev(xy, size[:2], yaw, np.array(centres)[:, :2],
                                              np.array(sizes)[:, :2], np.array(yaws)).any():
            return False
        kinds.append(kind), centres.append([xy[0], xy[1], size[2] / 2]), sizes.append(size), yaws.append(yaw)
        return True

    for kind, lateral, yaw, size in zone:
        free(kind, lateral, size, yaw, need_terrain=False)
    edge = ROAD_HALF_WIDTH + SIDEWALK_WIDTH
    density = max(opts.static_density, 1e-3)
    for side in (-1, 1):
        s = road.path[0, 0] + rng.uniform(0, 10)
        while s < road.path[-1, 0] and opts.static_density > 0:
            size = np.array([rng.uniform(8, 20), rng.uniform(8, 30), rng.uniform(4, 24)])
            lateral = side * (edge + rng.uniform(0.5, 6) + size[0] / 2)
            xy, heading = road.pose_at(s + size[1] / 2, lateral)
            if rng.random() < 0.75:
                free("building", xy, size, float(heading), True)
            s += size[1] + rng.uniform(1, 12) / density
            if rng.random() < 0.6:  # trees and hedges in the gaps, near the kerb
                kind = "tree" if rng.random() < 0.75 else "hedge"
                tree_size = _size(rng, kind)
                xy, heading = road.pose_at(s - 2, side * (edge + 0.6 + tree_size[0] / 2))
                free(kind, xy, tree_size, float(heading + (0 if kind == "hedge" else rng.uniform(0, 1))), True)
        s = road.path[0, 0] + rng.uniform(0, 30)
        while s < road.path[-1, 0] and opts.static_density > 0:  # poles on the sidewalk edge
            xy, heading = road.pose_at(s, side * (ROAD_HALF_WIDTH + 0.4))
            if road.classify(xy[None])[0] != TERRAIN:
                free("pole", xy, _size(rng, "pole"), float(heading), False)
            s += rng.uniform(20, 40) / density
    return kinds, np.array(centres).reshape(-1, 3), np.array(sizes).reshape(-1, 3), np.array(yaws)


def _ego_route(rng, times: np.ndarray, constant: bool) -> tuple[RoadLayout, Trajectory, np.ndarray, tuple]:
    """The road and the ego's drive along it: speed knots every 3 s in 5-12 m/s, capped so the
    lateral acceleration stays under 2.5 m/s^2. Returns road, ego trajectory, ego speed (m/s)
    and the road positions the ego drives through (first, last; metres)."""
    cruise = rng.uniform(6, 10)
    knots = np.arange(times[0], times[-1] + 3, 3.0)
    target = np.full_like(times, cruise) if constant else np.interp(times, knots, rng.uniform(5, 12, len(knots)))
    road = _make_road(rng, float(target.sum() * DT) + 20, straight=constant)
    curvature = np.abs(np.gradient(np.unwrap(road.path[:, 3]), road.step))
    s_ego = np.zeros_like(times)
    for i in range(1, len(times)):
        cap = np.sqrt(2.5 / max(np.interp(s_ego[i - 1], road.path[:, 0], curvature), 1e-6))
        s_ego[i] = s_ego[i - 1] + min(target[i - 1], cap) * DT
    s_ego -= np.interp(0.0, times, s_ego)
    ego_speed = np.gradient(s_ego, DT)
    ego = _along_road(road, times, 0.0, 1, ego_speed, EGO_LATERAL)
    low, high = ego.xy.min(0) - 110, ego.xy.max(0) + 110  # where sensors look at the ground
    road.focus = (float(low[0]), float(low[1]), float(high[0]), float(high[1]))
    return road, ego, ego_speed, (s_ego[0], s_ego[-1])


class _Population:
    """Places the agents of one scene on its road, each only where it overlaps nothing placed
    before (``_Placer``). ``s_range``: the road positions the ego drives through (metres)."""

    def __init__(self, rng, times: np.ndarray, road: RoadLayout, placer: _Placer, s_range: tuple[float, float],
                 constant: bool):
        self.rng, self.times, self.road, self.placer = rng, times, road, placer
        self.s_range, self.constant = s_range, constant

    def lane_agent(self, kind, s0=None, lane=None, speed=None, stop=0.3):
        rng, times, road = self.rng, self.times, self.road
        lateral, direction = LANES[rng.integers(4)] if lane is None else lane
        s0 = rng.uniform(self.s_range[0] - 50, self.s_range[1] + 90) if s0 is None else s0
        cruise = rng.uniform(*KINDS[kind].speed) if speed is None else speed
        speed_t = _speed_profile(rng, times, cruise, self.constant, stop)
        size = _size(rng, kind)
        agent = Agent(kind, size, _along_road(road, times, s0, direction, speed_t, lateral), "lane",
                      float(rng.uniform(0.75, 1.1)))
        if kind == "truck" and (rng.random() < 0.4 or not any(a.kind == "trailer" for a in self.placer.agents)):
            trailer_size = _size(rng, "trailer")
            gap = direction * (size[1] / 2 + trailer_size[1] / 2 + 0.4)
            towed = Agent("trailer", trailer_size, _along_road(road, times, s0 - gap, direction, speed_t, lateral),
                          "towed", float(rng.uniform(0.75, 1.1)))
            return self.placer.add(agent, towed)
        return self.placer.add(agent)

    def parked_agent(self, kind, s0=None, on_sidewalk=False):
        rng, times = self.rng, self.times
        sign = rng.choice([-1, 1])
        lateral = sign * (ROAD_HALF_WIDTH + 0.8 if on_sidewalk else ROAD_HALF_WIDTH - 1.1)
        s0 = rng.uniform(self.s_range[0] - 40, self.s_range[1] + 60) if s0 is None else s0
        xy, heading = self.road.pose_at(s0, lateral)
        yaw = heading + (0 if sign < 0 else np.pi)
        traj = Trajectory(times, np.repeat(xy[None], len(times), 0), np.full_like(times, yaw))
        return self.placer.add(Agent(kind, _size(rng, kind), traj, "parked", float(rng.uniform(0.75, 1.1))))

    def pedestrian(self, kind="pedestrian", crossing=False, s0=None):
        rng, times = self.rng, self.times
        s0 = rng.uniform(self.s_range[0] - 30, self.s_range[1] + 50) if s0 is None else s0
        sign = rng.choice([-1, 1])
        speed = rng.uniform(*KINDS[kind].speed) * (rng.random() < 0.8)
        if crossing:
            xy, heading = self.road.pose_at(s0, sign * (ROAD_HALF_WIDTH + 1.0))
            traj = _straight(times, xy, float(heading - sign * np.pi / 2), np.full_like(times, speed))
            return self.placer.add(Agent(kind, _size(rng, kind), traj, "straight"))
        lateral = sign * (ROAD_HALF_WIDTH + rng.uniform(0.6, SIDEWALK_WIDTH - 0.6))
        speed_t = _speed_profile(rng, times, speed, self.constant, 0.2)
        traj = _along_road(self.road, times, s0, rng.choice([-1, 1]), speed_t, lateral)
        return self.placer.add(Agent(kind, _size(rng, kind), traj, "lane" if speed else "parked"))

    def cross_agent(self, kind):
        rng, road = self.rng, self.road
        if not len(road.cross):
            return False
        cx, cy, heading, half_length, _ = road.cross[rng.integers(len(road.cross))]
        direction = rng.choice([-1, 1])
        lateral = -1.75 * direction
        along = -direction * rng.uniform(10, half_length - 10)
        normal = np.array([-np.sin(heading), np.cos(heading)])
        start = np.array([cx, cy]) + along * np.array([np.cos(heading), np.sin(heading)]) + lateral * normal
        speed_t = _speed_profile(rng, self.times, rng.uniform(*KINDS[kind].speed), self.constant, 0.5)
        traj = _straight(self.times, start, float(heading + (0 if direction > 0 else np.pi)), speed_t)
        return self.placer.add(Agent(kind, _size(rng, kind), traj, "straight", float(rng.uniform(0.75, 1.1))))

    def zone_workers(self, side: int, s_zone: float) -> None:
        """The construction zone's slow vehicle and its worker (a few tries each to find room)."""
        rng, times = self.rng, self.times
        xy, heading = self.road.pose_at(s_zone + 8, side * (ROAD_HALF_WIDTH + SIDEWALK_WIDTH + 4.5))
        for _ in range(20):
            speed = 0.0 if rng.random() < 0.4 else rng.uniform(*KINDS["construction"].speed)
            traj = _straight(times, xy + rng.normal(0, 1.0, 2), float(heading), np.full_like(times, speed))
            if self.placer.add(Agent("construction", _size(rng, "construction"), traj, "straight", 1.0)):
                break
        for _ in range(10):
            wxy, wheading = self.road.pose_at(s_zone + rng.uniform(0, 16),
                                              side * (ROAD_HALF_WIDTH + SIDEWALK_WIDTH + 1.0))
            traj = _straight(times, wxy, float(wheading), np.full_like(times, rng.uniform(0.0, 0.8)))
            if self.placer.add(Agent("worker", _size(rng, "worker"), traj, "straight")):
                break

    def every_gmo_kind(self) -> None:
        """At least one agent of each of the eight GMO kinds near the ego route."""
        for kind in GMO_KINDS:
            for _ in range(60):
                if any(agent.kind == kind for agent in self.placer.agents):
                    break
                near = self.rng.uniform(self.s_range[0] - 10, self.s_range[1] + 40)
                if kind == "pedestrian":
                    self.pedestrian(s0=near)
                elif kind == "trailer":
                    self.lane_agent("truck", s0=near, stop=0.0)
                elif kind == "construction":
                    self.parked_agent(kind, s0=near)
                else:
                    self.lane_agent(kind, s0=near, stop=0.0)

    def traffic(self, opts: WorldOptions, ego_speed: np.ndarray) -> None:
        """Lane traffic, parked vehicles, pedestrians and cross traffic up to the option counts."""
        rng = self.rng
        lane_kinds = ["car"] * 14 + ["truck"] * 2 + ["bus", "motorcycle", "bicycle"]
        lane_speed = np.r_[ego_speed.mean(), rng.uniform(6, 13, 3)]

        def lane_traffic():
            kind = lane_kinds[rng.integers(len(lane_kinds))]
            if kind == "bicycle":  # bicycles ride at the kerb, with the traffic
                side = rng.choice([-1, 1])
                return self.lane_agent(kind, lane=(side * 7.0, -side))
            lane = int(rng.integers(4))
            low, high = KINDS[kind].speed  # each lane flows at its own pace, so few catch up
            speed = float(np.clip(lane_speed[lane] * rng.uniform(0.92, 1.08), low, high))
            return self.lane_agent(kind, lane=LANES[lane], speed=speed)

        parked_kinds = ["car"] * 10 + ["truck", "motorcycle", "bicycle"]

        def parked():
            kind = parked_kinds[rng.integers(len(parked_kinds))]
            return self.parked_agent(kind, on_sidewalk=kind == "bicycle")

        cross_kinds = ["car", "car", "car", "truck", "motorcycle", "bus"]
        _fill(opts.num_lane_agents, lane_traffic)
        _fill(opts.num_parked, parked)
        _fill(opts.num_pedestrians,
              lambda: self.pedestrian("child" if rng.random() < 0.1 else "pedestrian", crossing=rng.random() < 0.15))
        _fill(opts.num_cross_agents, lambda: self.cross_agent(cross_kinds[rng.integers(6)]))


def _fill(target: int, place) -> None:
    """Call ``place()`` until ``target`` of them succeeded (or 5 x target attempts)."""
    placed = 0
    for _ in range(5 * target):
        placed += bool(place())
        if placed >= target:
            break


def _construction_zone(rng, road: RoadLayout, s_range: tuple[float, float]) -> tuple[int, float, list]:
    """Barriers and cones beside the road ahead of the ego: (side, road position, zone items)."""
    side = rng.choice([-1, 1])
    s_zone = rng.uniform(s_range[0] + 15, s_range[1] + 40)
    zone = []
    for k in range(7):
        xy, heading = road.pose_at(s_zone + 2.6 * k, side * (ROAD_HALF_WIDTH + 0.4))
        zone.append(("barrier", xy, float(heading), _size(rng, "barrier")))
    for k in range(5):
        xy, heading = road.pose_at(s_zone + 3.5 * k - 2, side * (ROAD_HALF_WIDTH - 1.0))
        zone.append(("cone", xy, float(heading), _size(rng, "cone")))
    return side, s_zone, zone


def _in_range(agents: list[Agent], ego: Trajectory, opts: WorldOptions) -> list[Agent]:
    """The agents within ``opts.range_margin`` (|x|, |y| in the ego frame) at every key frame."""
    key_times = np.arange(opts.frames_per_scene) * opts.key_frame_interval
    ego_xy, ego_yaw = ego.at(key_times)
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    kept = []
    for agent in agents:
        offset = agent.trajectory.at(key_times)[0] - ego_xy
        local = np.stack([c * offset[:, 0] + s * offset[:, 1], -s * offset[:, 0] + c * offset[:, 1]], 1)
        if np.abs(local).max() < opts.range_margin:
            kept.append(agent)
    return kept


def build_world(seed: int, index: int, opts: WorldOptions, name: str) -> SceneWorld:
    """The world of scene ``index`` for ``seed``; see the module docstring. The steps draw from
    one generator in a fixed order, so a seed gives the same world."""
    rng = np.random.default_rng([seed, index, 0x5EED])
    times = np.arange(-2.0, opts.duration + 2.0 + DT / 2, DT)
    road, ego, ego_speed, s_range = _ego_route(rng, times, opts.constant_velocity)
    side, s_zone, zone = _construction_zone(rng, road, s_range)
    static_kinds, static_centres, static_sizes, static_yaws = _statics(rng, road, opts, zone)
    placer = _Placer((static_centres, static_sizes, static_yaws), ego, check_every=2)
    population = _Population(rng, times, road, placer, s_range, opts.constant_velocity)
    population.zone_workers(side, s_zone)
    population.every_gmo_kind()
    population.traffic(opts, ego_speed)
    agents = _in_range(placer.agents, ego, opts) if opts.keep_in_range else placer.agents
    start = 1533151603547590 + index * 3_600_000_000 + int(rng.integers(0, 1_000_000))
    return SceneWorld(
        name=name, index=index, location=LOCATIONS[index % len(LOCATIONS)], start_timestamp=start, options=opts,
        road=road, ego=ego, static_kinds=static_kinds, static_centres=static_centres, static_sizes=static_sizes,
        static_yaws=static_yaws, agents=agents,
    )


def custom_world(name: str, index: int, opts: WorldOptions, ego_speed: float = 0.0,
                 statics: list[tuple[str, tuple[float, float], tuple[float, float, float], float]] = (),
                 agents: list[tuple[str, tuple[float, float], float, tuple[float, float, float], float]] = (),
                 start_xy: tuple[float, float] = (500.0, 500.0)) -> SceneWorld:
    """A hand-made scene on a straight road along +x (for tests and examples).

    The ego starts at ``start_xy`` (global, m) heading +x at ``ego_speed`` m/s. ``statics``:
    (kind, (x, y) ego-start-relative m, (w, l, h) m, yaw rad); ``agents``: (kind, (x, y) at t = 0
    relative to the ego start, yaw rad, (w, l, h) m, speed m/s along the yaw, constant)."""
    times = np.arange(-2.0, opts.duration + 2.0 + DT / 2, DT)
    s = np.arange(-400.0, 400.0 + 0.25, 0.5)
    origin = np.asarray(start_xy, dtype=np.float64)
    path = np.stack([s, s + origin[0], np.full_like(s, origin[1] - EGO_LATERAL), np.zeros_like(s)], 1)
    road = RoadLayout(path, 0.5, ROAD_HALF_WIDTH, SIDEWALK_WIDTH, np.zeros((0, 5)),
                      focus=(origin[0] - 150, origin[1] - 150, origin[0] + 150 + ego_speed * opts.duration,
                             origin[1] + 150))
    ego = _straight(times, origin, 0.0, np.full_like(times, float(ego_speed)))
    kinds = [kind for kind, *_ in statics]
    centres = np.array([[origin[0] + x, origin[1] + y, size[2] / 2] for _, (x, y), size, _ in statics]).reshape(-1, 3)
    sizes = np.array([size for _, _, size, _ in statics], dtype=np.float64).reshape(-1, 3)
    yaws = np.array([yaw for *_, yaw in statics], dtype=np.float64)
    moving = [Agent(kind, np.asarray(size, dtype=np.float64),
                    _straight(times, origin + np.asarray(xy), float(yaw), np.full_like(times, float(speed))),
                    "straight" if speed else "parked")
              for kind, xy, yaw, size, speed in agents]
    return SceneWorld(name=name, index=index, location=LOCATIONS[0], start_timestamp=1533151603547590 + index * 10**9,
                      options=opts, road=road, ego=ego, static_kinds=kinds, static_centres=centres, static_sizes=sizes,
                      static_yaws=yaws, agents=moving)
