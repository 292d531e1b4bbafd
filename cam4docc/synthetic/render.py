"""Ray casting of the synthetic world: camera images (z-buffered, shaded, textured) and LiDAR
sweeps, against the same boxes and ground plane.

Each box is only tested against the rays that can hit it: for a camera, the pixels inside the
box's projected bounding rectangle (clipped at the near plane); for the LiDAR, the rays inside
the cone of its bounding sphere. The slab test itself is ``geometry.ray_box_intersection``.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from cam4docc import geometry as geo
from cam4docc.synthetic import catalog as cat
from cam4docc.synthetic.world import BoxSet, RoadLayout

SUN = np.array([0.35, 0.25, 0.9]) / np.linalg.norm([0.35, 0.25, 0.9])
HAZE = np.array([0.75, 0.80, 0.86])
NEAR = 0.1  # metres, camera near plane
_SIGNS = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], dtype=np.float64)
_GROUND_TABLE = np.array([cat.GROUND_COLOURS.get(c, (0.0, 0.0, 0.0)) for c in range(17)])
_GROUND_REFLECTIVITY = np.array([cat.GROUND_REFLECTIVITY.get(c, 0.2) for c in range(17)])
_EDGES = np.array([(i, i ^ bit) for i in range(8) for bit in (4, 2, 1) if not i & bit])  # 12 x 2


@dataclasses.dataclass
class CameraRender:
    """``image`` H x W x 3 uint8; ``box_index`` H x W (index into the BoxSet, -1 = ground/sky);
    ``depth`` H x W metres along the optical axis (inf = sky); ``own_pixels`` N: pixels each box
    would cover with nothing in front of it (for visibility)."""

    image: np.ndarray
    box_index: np.ndarray
    depth: np.ndarray
    own_pixels: np.ndarray


def box_corners_batch(boxes: BoxSet) -> np.ndarray:
    """Corners ``N x 8 x 3`` (global, metres) of upright boxes, in ``geometry.box_corners`` order."""
    half = np.stack([boxes.sizes[:, 1], boxes.sizes[:, 0], boxes.sizes[:, 2]], 1)[:, None] / 2 * _SIGNS
    c, s = np.cos(boxes.yaws)[:, None], np.sin(boxes.yaws)[:, None]
    x = c * half[..., 0] - s * half[..., 1]
    y = s * half[..., 0] + c * half[..., 1]
    return np.stack([x, y, half[..., 2]], -1) + boxes.centres[:, None]


def _hash(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer lattice cell (a, b)."""
    return np.modf(np.abs(np.sin(a * 12.9898 + b * 78.233 + 0.5)) * 43758.5453)[0]


def _zbuffer(origin, directions, boxes: BoxSet, candidates):
    """Nearest hit per ray over ``candidates`` = iterable of (box index, ray indices)."""
    count = len(directions)
    t_best, box = np.full(count, np.inf), np.full(count, -1)
    face, local = np.full(count, -1), np.zeros((count, 3))
    own = np.zeros(len(boxes), dtype=np.int64)
    for i, rays in candidates:
        t, f, loc = geo.ray_box_intersection(origin, directions[rays], boxes.centres[i], boxes.sizes[i],
                                             boxes.rotation(i))
        own[i] = np.count_nonzero(np.isfinite(t))
        closer = t < t_best[rays]
        chosen = rays[closer]
        t_best[chosen], box[chosen], face[chosen], local[chosen] = t[closer], i, f[closer], loc[closer]
    return t_best, box, face, local, own


def _ground(origin, directions, t_best, far):
    """Rays that meet the ground (z = 0) before any box, within ``far`` ray units."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(directions[:, 2] < 0, -origin[2] / directions[:, 2], np.inf)
    return (t_ground < t_best) & (t_ground < far), t_ground


_VEHICLES = np.array([cat.CAR, cat.BUS, cat.TRUCK, cat.CONSTRUCTION, cat.MOTORCYCLE, cat.TRAILER])


def _box_texture(classes, axis, local, sizes) -> np.ndarray:
    """Brightness multiplier per box hit: windows, wheels, clothing, facades, foliage, stripes."""
    shade = np.ones(len(classes))
    z_up = local[:, 2] + sizes[:, 2] / 2
    relative = z_up / sizes[:, 2]
    side = axis != 2

    def group(mask):  # indices of one kind of surface, and their heights
        index = np.flatnonzero(mask)
        return index, relative[index]

    index, height = group(np.isin(classes, _VEHICLES) & side)
    shade[index[(height > 0.62) & (height < 0.92) & (classes[index] != cat.TRAILER)]] *= 0.42  # windows
    shade[index[height < 0.2]] *= 0.45  # wheels and sills
    index, height = group(classes == cat.PEDESTRIAN)
    shade[index[height < 0.45]] *= 0.55  # trousers
    shade[index[height > 0.86]] *= 0.75  # head
    index, _ = group((classes == cat.MANMADE) & (sizes[:, 0] > 2) & side)
    across = np.mod(np.where(axis[index] == 0, local[index, 1], local[index, 0]), 3.0)
    level = np.mod(z_up[index], 3.2)
    shade[index[(across > 0.8) & (across < 2.2) & (level > 1.0) & (level < 2.4)]] *= 0.5  # windows
    index, _ = group(classes == cat.VEGETATION)
    cells = np.floor(local[index] * 2.5)
    shade[index] *= 0.7 + 0.45 * _hash(cells[:, 0] + 7 * cells[:, 2], cells[:, 1])
    index, _ = group(classes == cat.BARRIER)
    shade[index[np.mod((local[index, 0] + local[index, 1] + z_up[index]) * 1.5, 2.0) < 1.0]] *= 0.6
    index, height = group(classes == cat.TRAFFIC_CONE)
    shade[index[(height > 0.45) & (height < 0.65)]] *= 1.25
    fine = np.floor(local * 8)
    return shade * (0.96 + 0.08 * _hash(fine[:, 0] + 3 * fine[:, 2], fine[:, 1]))


def _ground_colour(road: RoadLayout, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Colour ``M x 3`` and class ``M`` of ground points ``M x 2`` (global)."""
    classes, s, lateral = road.classify(xy, return_coordinates=True)
    colours = _GROUND_TABLE[classes]
    coarse, fine = np.floor(xy / 1.3), np.floor(xy * 3)
    grain = 0.9 + 0.2 * _hash(fine[:, 0], fine[:, 1])
    terrain = classes == cat.TERRAIN
    grain[terrain] *= 0.75 + 0.45 * _hash(coarse[terrain, 0], coarse[terrain, 1])
    sidewalk = classes == cat.SIDEWALK
    grain[sidewalk & ((np.mod(s, 1.5) < 0.06) | (np.mod(lateral, 1.5) < 0.06))] *= 0.75
    colours = colours * grain[:, None]
    main = (classes == cat.DRIVEABLE) & (np.abs(lateral) < road.road_half_width)
    distance = np.abs(lateral)
    marking = main & ((distance < 0.08) | ((np.abs(distance - 3.5) < 0.07) & (np.mod(s, 9.0) < 3.0))
                      | (np.abs(distance - road.road_half_width + 0.3) < 0.08))
    colours[marking] = (0.86, 0.86, 0.80)
    return colours, classes


def _shade(distance, normals, colours) -> np.ndarray:
    """Lambert shading under the sun plus distance haze; ``distance`` metres."""
    lambert = 0.5 + 0.5 * np.clip(normals @ SUN, 0, 1)
    fog = np.exp(-distance / 500.0)[:, None]
    return colours * (lambert[:, None] * fog) + HAZE * (1 - fog)


_FACE_NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], dtype=np.float64)


def _face_normals(face: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Global unit normals ``M x 3`` of entry faces ``M`` (``ray_box_intersection`` codes) of boxes
    with yaws ``M``."""
    normal = _FACE_NORMALS[face]
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * normal[:, 0] - s * normal[:, 1], s * normal[:, 0] + c * normal[:, 1], normal[:, 2]], 1)


@functools.lru_cache(maxsize=16)
def _camera_rays(fx: float, fy: float, cx: float, cy: float, height: int, width: int):
    """Rays through the pixel centres in the camera frame, ``(H * W) x 3`` with z = 1, and their lengths."""
    rows, cols = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    rays = np.stack([(cols - cx) / fx, (rows - cy) / fy, np.ones_like(cols)], -1).reshape(-1, 3)
    rays.setflags(write=False)
    lengths = np.linalg.norm(rays, axis=1)
    lengths.setflags(write=False)
    return rays, lengths


def render_camera(boxes: BoxSet, road: RoadLayout, global_from_camera: np.ndarray, intrinsic: np.ndarray,
                  image_size: tuple[int, int], far: float = 150.0) -> CameraRender:
    """Render one camera: ``global_from_camera`` 4 x 4, ``intrinsic`` 3 x 3 for ``image_size``
    (H, W) pixels; boxes farther than ``far`` metres are left out."""
    height, width = image_size
    camera_from_global = geo.invert_transform(global_from_camera)
    origin = global_from_camera[:3, 3]
    fx, fy, cx, cy = intrinsic[0, 0], intrinsic[1, 1], intrinsic[0, 2], intrinsic[1, 2]
    rays_camera, ray_lengths = _camera_rays(float(fx), float(fy), float(cx), float(cy), int(height), int(width))
    directions = rays_camera @ global_from_camera[:3, :3].T  # t = depth along the optical axis

    near_enough = np.linalg.norm(boxes.centres - origin, axis=1) - boxes.radii < far
    corners = geo.transform_points(camera_from_global, box_corners_batch(boxes).reshape(-1, 3)).reshape(-1, 8, 3)
    a, b = corners[:, _EDGES[:, 0]], corners[:, _EDGES[:, 1]]
    with np.errstate(divide="ignore", invalid="ignore"):
        fraction = (NEAR - a[..., 2]) / (b[..., 2] - a[..., 2])
    crossing = (a[..., 2] - NEAR) * (b[..., 2] - NEAR) < 0
    clipped = a + np.where(crossing, fraction, 0)[..., None] * (b - a)
    points = np.concatenate([corners, clipped], 1)
    valid = np.concatenate([corners[..., 2] >= NEAR, crossing], 1)
    z = np.where(valid, np.maximum(points[..., 2], NEAR), 1.0)
    u, v = fx * points[..., 0] / z + cx, fy * points[..., 1] / z + cy
    big = 1e9
    col_lo = np.ceil(np.where(valid, u, big).min(1) - 0.5).clip(0, width)
    col_hi = np.floor(np.where(valid, u, -big).max(1) - 0.5).clip(-1, width - 1)
    row_lo = np.ceil(np.where(valid, v, big).min(1) - 0.5).clip(0, height)
    row_hi = np.floor(np.where(valid, v, -big).max(1) - 0.5).clip(-1, height - 1)
    visible = near_enough & valid.any(1) & (col_lo <= col_hi) & (row_lo <= row_hi)

    def candidates():
        for i in np.nonzero(visible)[0]:
            r = np.arange(row_lo[i], row_hi[i] + 1, dtype=np.int64)
            c = np.arange(col_lo[i], col_hi[i] + 1, dtype=np.int64)
            yield i, (r[:, None] * width + c).ravel()

    t, box, face, local, own = _zbuffer(origin, directions, boxes, candidates())
    on_ground, t_ground = _ground(origin, directions, t, far=1000.0)
    colours = np.zeros((len(directions), 3))
    hit = box >= 0
    if hit.any():
        index = box[hit]
        base = boxes.colours[index] * _box_texture(boxes.classes[index], face[hit] // 2, local[hit],
                                                   boxes.sizes[index])[:, None]
        colours[hit] = _shade(t[hit] * ray_lengths[hit], _face_normals(face[hit], boxes.yaws[index]), base)
    if on_ground.any():
        points_ground = origin[:2] + t_ground[on_ground, None] * directions[on_ground, :2]
        base, _ = _ground_colour(road, points_ground)
        colours[on_ground] = _shade(t_ground[on_ground] * ray_lengths[on_ground], np.array([[0.0, 0.0, 1.0]]), base)
        box[on_ground], t[on_ground] = -1, t_ground[on_ground]
    sky = ~hit & ~on_ground
    elevation = directions[sky, 2] / np.linalg.norm(directions[sky], axis=1)
    blend = np.clip(elevation * 4, 0, 1)[:, None]
    colours[sky] = np.asarray(cat.SKY_COLOUR) * blend + HAZE * (1 - blend)
    image = (np.clip(colours, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(height, width, 3)
    return CameraRender(image, box.reshape(height, width), t.reshape(height, width), own)


def render_lidar(boxes: BoxSet, road: RoadLayout, global_from_lidar: np.ndarray, directions_lidar: np.ndarray,
                 rings: np.ndarray, max_range: float, rng: np.random.Generator, noise: float = 0.01):
    """One LiDAR sweep at one instant. ``directions_lidar`` R x 3 unit rays, ``rings`` R.

    Returns points ``P x 5`` float32 (x, y, z in the LiDAR frame [m], intensity 0..255, ring) and
    the index ``P`` of the box each point hit (-1 = ground). Returns within 1..``max_range`` m only.
    """
    origin = global_from_lidar[:3, 3]
    directions = directions_lidar @ global_from_lidar[:3, :3].T
    offset = boxes.centres - origin
    distance = np.linalg.norm(offset, axis=1)
    radii = boxes.radii

    def candidates():
        for i in np.nonzero(distance - radii < max_range)[0]:
            if distance[i] <= radii[i]:
                yield i, np.arange(len(directions))
                continue
            cosine = np.sqrt(1 - (radii[i] / distance[i]) ** 2)
            rays = np.nonzero(directions @ (offset[i] / distance[i]) >= cosine - 1e-9)[0]
            if len(rays):
                yield i, rays

    t, box, face, local, _ = _zbuffer(origin, directions, boxes, candidates())
    on_ground, t_ground = _ground(origin, directions, t, far=max_range)
    t = np.where(on_ground, t_ground, t)
    box = np.where(on_ground, -1, box)
    keep = (t >= 1.0) & (t <= max_range)
    hit_box = box[keep]
    normals = np.zeros((keep.sum(), 3))
    normals[hit_box < 0] = (0, 0, 1)
    objects = hit_box >= 0
    normals[objects] = _face_normals(face[keep][objects], boxes.yaws[hit_box[objects]])
    reflectivity = np.empty(keep.sum())
    reflectivity[objects] = boxes.reflectivity[hit_box[objects]]
    if (~objects).any():
        ground_xy = origin[:2] + t[keep][~objects, None] * directions[keep][~objects, :2]
        ground_class = road.classify(ground_xy)
        reflectivity[~objects] = _GROUND_REFLECTIVITY[ground_class]
    incidence = np.abs(np.sum(normals * directions[keep], 1))
    intensity = np.clip(255 * reflectivity * (0.25 + 0.75 * incidence) + rng.normal(0, 2, keep.sum()), 0, 255)
    ranges = t[keep] + np.clip(rng.normal(0, noise, keep.sum()), -3 * noise, 3 * noise)
    xyz = ranges[:, None] * directions_lidar[keep]
    points = np.concatenate([xyz, intensity[:, None], rings[keep, None]], 1).astype(np.float32)
    return points, hit_box
