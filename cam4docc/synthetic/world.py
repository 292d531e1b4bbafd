"""The synthetic 3D world of one scene: a flat ground (z = 0 in the global frame) with a road
layout, static structures and moving agents as upright oriented boxes, and the ego trajectory.

Everything is analytic: ``SceneWorld.boxes_at(t)`` gives every box at time ``t`` (seconds from
the scene start) and ``RoadLayout.classify`` gives the ground class of any global (x, y).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from cam4docc import geometry as geo
from cam4docc.synthetic.catalog import DRIVEABLE, KINDS, SIDEWALK, TERRAIN


@dataclasses.dataclass
class WorldOptions:
    """Named generation options (``generate(..., **options)``). Counts are per scene."""

    frames_per_scene: int = 40  # 2 Hz key frames
    key_frame_interval: float = 0.5  # seconds between key frames: 0.5 nuScenes (2 Hz), 0.2 Lyft (5 Hz)
    image_size: tuple[int, int] = (900, 1600)  # (H, W) pixels; intrinsics scale with it
    lidar_azimuth_steps: int = 1084  # LiDAR columns per sweep (32 rings each)
    num_lane_agents: int = 40  # vehicles driving along the main road
    num_parked: int = 30  # parked vehicles along the kerb
    num_pedestrians: int = 40
    num_cross_agents: int = 8  # traffic on the cross roads
    static_density: float = 1.0  # scales buildings, trees, poles
    constant_velocity: bool = False  # straight road, constant ego and agent velocities
    keep_in_range: bool = False  # drop agents that ever leave +-range_margin m of the ego
    range_margin: float = 45.0
    gap_fraction: float = 0.12  # share of tracks that lose one annotation in the middle
    annotation_radius: float = 80.0  # metres from the ego within which objects are annotated
    annotate_unseen: bool = True  # False: skip objects without LiDAR points or visible pixels
    camera_far: float = 150.0  # metres; boxes beyond are not rendered in images
    lidar_range: float = 80.0
    jpeg_quality: int = 92
    noise_voxels: int = 40  # class-0 (noise) voxels per occupancy file

    def check(self) -> "WorldOptions":
        """Raise ValueError naming the option that is out of range."""
        h, w = self.image_size
        problems = []
        if self.frames_per_scene < 1:
            problems.append(f"frames_per_scene must be >= 1, got {self.frames_per_scene}")
        if not (8 <= h <= 4000 and 8 <= w <= 8000):
            problems.append(f"image_size must be (H, W) within 8..4000 x 8..8000, got {self.image_size}")
        if self.lidar_azimuth_steps < 16:
            problems.append(f"lidar_azimuth_steps must be >= 16, got {self.lidar_azimuth_steps}")
        for name in ("num_lane_agents", "num_parked", "num_pedestrians", "num_cross_agents", "noise_voxels"):
            if getattr(self, name) < 0:
                problems.append(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.gap_fraction <= 1:
            problems.append(f"gap_fraction must be in [0, 1], got {self.gap_fraction}")
        if not 0 <= self.static_density <= 10:
            problems.append(f"static_density must be in [0, 10], got {self.static_density}")
        if not 1 <= self.jpeg_quality <= 100:
            problems.append(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        for name in ("annotation_radius", "camera_far", "lidar_range", "range_margin", "key_frame_interval"):
            if not getattr(self, name) > 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        if problems:
            raise ValueError("invalid synthetic world options: " + "; ".join(problems))
        return self

    @property
    def duration(self) -> float:
        """Seconds from the first to the last key frame."""
        return self.key_frame_interval * (self.frames_per_scene - 1)


@dataclasses.dataclass
class Trajectory:
    """Planar motion sampled densely in time: ``times`` (T,) s, ``xy`` (T x 2) m, ``yaw`` (T,) rad
    (unwrapped). ``at`` interpolates linearly, so a constant-velocity track is reproduced exactly."""

    times: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray

    def at(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Time(s) ``...`` s -> position ``... x 2`` m and yaw ``...`` rad (clamped at the ends)."""
        t = np.asarray(t, dtype=np.float64)
        x = np.interp(t, self.times, self.xy[:, 0])
        y = np.interp(t, self.times, self.xy[:, 1])
        return np.stack([x, y], -1), np.interp(t, self.times, self.yaw)

    def velocity(self, t: float) -> np.ndarray:
        """Velocity (2,) m/s at time ``t`` (central difference over 0.1 s)."""
        (a, _), (b, _) = self.at(t - 0.05), self.at(t + 0.05)
        return (b - a) / 0.1


@dataclasses.dataclass
class RoadLayout:
    """A main road along a smooth centreline plus straight cross roads, with sidewalks.

    ``path`` (P x 4): arc length s, x, y, heading of the centreline, sampled every ``step`` m.
    ``cross`` (C x 5): centre x, y, heading, half length, half width of each cross road.
    """

    path: np.ndarray
    step: float
    road_half_width: float
    sidewalk_width: float
    cross: np.ndarray
    focus: tuple[float, float, float, float] | None = None  # x0, y0, x1, y1: where queries concentrate

    RASTER_SPACING = 1.0  # metres

    def __post_init__(self) -> None:
        self._tree = cKDTree(self.path[:, 1:3])
        self._raster = None

    def _exact_coordinates(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        _, nearest = self._tree.query(xy)
        sample = self.path[nearest]
        heading = sample[:, 3]
        dx, dy = xy[:, 0] - sample[:, 1], xy[:, 1] - sample[:, 2]
        along = dx * np.cos(heading) + dy * np.sin(heading)
        return sample[:, 0] + along, -dx * np.sin(heading) + dy * np.cos(heading)

    def pose_at(self, s: np.ndarray, lateral: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Arc length(s) ``...`` m and lateral offset (left +, m) -> global xy ``... x 2`` and heading."""
        s = np.asarray(s, dtype=np.float64)
        x = np.interp(s, self.path[:, 0], self.path[:, 1])
        y = np.interp(s, self.path[:, 0], self.path[:, 2])
        heading = np.interp(s, self.path[:, 0], self.path[:, 3])
        lateral = np.asarray(lateral, dtype=np.float64)
        xy = np.stack([x - lateral * np.sin(heading), y + lateral * np.cos(heading)], -1)
        return xy, heading

    def road_coordinates(self, xy: np.ndarray, need_s: bool = True) -> tuple[np.ndarray | None, np.ndarray]:
        """Global points ``N x 2`` -> (arc length s, signed lateral offset) w.r.t. the main road, m.

        Inside ``focus`` they are interpolated bilinearly from a 1 m raster of exact values (the
        fields are smooth near the road: error < 1 cm for curve radii >= 25 m); elsewhere exact.
        With ``need_s=False`` only the lateral offset is computed (s is None)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if self.focus is None:
            return self._exact_coordinates(xy)
        if self._raster is None:
            x0, y0, x1, y1 = self.focus
            gx = np.arange(x0, x1 + self.RASTER_SPACING, self.RASTER_SPACING)
            gy = np.arange(y0, y1 + self.RASTER_SPACING, self.RASTER_SPACING)
            nodes = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
            s_nodes, lateral_nodes = self._exact_coordinates(nodes)
            self._raster = (x0, y0, s_nodes.reshape(len(gx), len(gy)), lateral_nodes.reshape(len(gx), len(gy)))
        x0, y0, s_grid, lateral_grid = self._raster
        u = (xy[:, 0] - x0) / self.RASTER_SPACING
        v = (xy[:, 1] - y0) / self.RASTER_SPACING
        inside = (u >= 0) & (v >= 0) & (u < s_grid.shape[0] - 1) & (v < s_grid.shape[1] - 1)
        s, lateral = np.empty(len(xy)), np.empty(len(xy))
        if (~inside).any():
            s[~inside], lateral[~inside] = self._exact_coordinates(xy[~inside])
        i, j = np.floor(u[inside]).astype(np.int64), np.floor(v[inside]).astype(np.int64)
        fu, fv = u[inside] - i, v[inside] - j
        for out, grid in ((s, s_grid), (lateral, lateral_grid))[0 if need_s else 1:]:
            out[inside] = (grid[i, j] * (1 - fu) * (1 - fv) + grid[i + 1, j] * fu * (1 - fv)
                           + grid[i, j + 1] * (1 - fu) * fv + grid[i + 1, j + 1] * fu * fv)
        return (s if need_s else None), lateral

    def cross_coordinates(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points ``N x 2`` -> coordinates (C x N along, C x N across) in each cross road's frame."""
        if len(self.cross) == 0:
            return np.zeros((0, len(xy))), np.zeros((0, len(xy)))
        dx = xy[None, :, 0] - self.cross[:, None, 0]
        dy = xy[None, :, 1] - self.cross[:, None, 1]
        c, s = np.cos(self.cross[:, 2])[:, None], np.sin(self.cross[:, 2])[:, None]
        return dx * c + dy * s, -dx * s + dy * c

    def classify(self, xy: np.ndarray, return_coordinates: bool = False):
        """Ground class (DRIVEABLE / SIDEWALK / TERRAIN) of global points ``N x 2``; with
        ``return_coordinates`` also their main-road (s, lateral) coordinates (N each, metres)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        s, lateral = self.road_coordinates(xy, need_s=return_coordinates)
        distance = np.abs(lateral)
        classes = np.full(len(xy), TERRAIN, dtype=np.int64)
        classes[distance < self.road_half_width + self.sidewalk_width] = SIDEWALK
        road = distance < self.road_half_width
        along, across = self.cross_coordinates(xy)
        if len(self.cross):
            inside = np.abs(along) < self.cross[:, 3:4]
            classes[np.any(inside & (np.abs(across) < self.cross[:, 4:5] + self.sidewalk_width), 0)] = SIDEWALK
            road |= np.any(inside & (np.abs(across) < self.cross[:, 4:5]), 0)
        classes[road] = DRIVEABLE
        return (classes, s, lateral) if return_coordinates else classes


@dataclasses.dataclass
class Agent:
    """A moving (or parked) object: ``kind`` names a ``catalog.Kind``; ``size`` (w, l, h) m."""

    kind: str
    size: np.ndarray
    trajectory: Trajectory
    motion: str  # parked | lane | follow | straight | towed ...
    brightness: float = 1.0  # per-instance paint variation


@dataclasses.dataclass
class BoxSet:
    """Upright boxes at one instant: ``centres`` N x 3 m (global), ``sizes`` N x 3 (w, l, h) m,
    ``yaws`` N rad, ``classes`` N (OpenOccupancy ids), ``colours`` N x 3 (0..1), ``reflectivity`` N,
    ``ids`` N (0..S-1 static, S.. agents)."""

    centres: np.ndarray
    sizes: np.ndarray
    yaws: np.ndarray
    classes: np.ndarray
    colours: np.ndarray
    reflectivity: np.ndarray
    ids: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)

    def rotation(self, i: int) -> np.ndarray:
        return geo.yaw_to_matrix(self.yaws[i])

    def select(self, mask: np.ndarray) -> "BoxSet":
        return BoxSet(*(getattr(self, f.name)[mask] for f in dataclasses.fields(self)))

    @property
    def radii(self) -> np.ndarray:
        """Bounding-sphere radius of each box, m."""
        return 0.5 * np.linalg.norm(self.sizes, axis=1)


@dataclasses.dataclass
class SceneWorld:
    """One scene. ``statics``: kinds (S,), centres S x 3, sizes S x 3, yaws S (global frame)."""

    name: str
    index: int
    location: str
    start_timestamp: int  # microseconds, first key frame
    options: WorldOptions
    road: RoadLayout
    ego: Trajectory
    static_kinds: list[str]
    static_centres: np.ndarray
    static_sizes: np.ndarray
    static_yaws: np.ndarray
    agents: list[Agent]

    @property
    def num_static(self) -> int:
        return len(self.static_kinds)

    def ego_transform(self, t: float) -> np.ndarray:
        """global_from_ego (4 x 4) at time ``t`` s; the ego origin is on the ground."""
        xy, yaw = self.ego.at(t)
        return geo.make_transform(geo.yaw_to_matrix(float(yaw)), [xy[0], xy[1], 0.0])

    def boxes_at(self, t: float) -> BoxSet:
        """Every static box and every agent at time ``t`` s (agents after statics)."""
        kinds = self.static_kinds + [agent.kind for agent in self.agents]
        if self.agents:
            poses = [agent.trajectory.at(t) for agent in self.agents]
            sizes = np.stack([agent.size for agent in self.agents])
            agent_centres = np.stack([np.r_[xy, size[2] / 2] for (xy, _), size in zip(poses, sizes)])
            agent_yaws = np.array([float(yaw) for _, yaw in poses])
        else:
            sizes, agent_centres, agent_yaws = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
        brightness = np.r_[np.ones(self.num_static), [agent.brightness for agent in self.agents]]
        return BoxSet(
            centres=np.concatenate([self.static_centres.reshape(-1, 3), agent_centres]),
            sizes=np.concatenate([self.static_sizes.reshape(-1, 3), sizes]),
            yaws=np.concatenate([self.static_yaws.reshape(-1), agent_yaws]),
            classes=np.array([KINDS[k].occupancy_class for k in kinds], dtype=np.int64),
            colours=np.array([KINDS[k].colour for k in kinds], dtype=np.float64).reshape(-1, 3) * brightness[:, None],
            reflectivity=np.array([KINDS[k].reflectivity for k in kinds], dtype=np.float64),
            ids=np.arange(len(kinds)),
        )
