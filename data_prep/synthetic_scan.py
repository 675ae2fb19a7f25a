"""Area maps of the synthetic benchmark, captured like the real ones: indoor by panoramic
scanner stations in every room (S3DIS was scanned that way), outdoor by a rotating multi-beam
LiDAR along the drive (KITTI). Only surfaces a sensor could see end up in the map: no floor
undersides, wall interiors or building backs, which no real map contains either.
"""

from __future__ import annotations

import numpy as np

from data_prep import synthetic_render, synthetic_scene, synthetic_views

RANGE_NOISE_M = 0.003  # scanner range noise (Matterport / Velodyne class: mm to cm)


def sphere_directions(count: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform random unit vectors f64[count, 3]."""
    directions = rng.normal(size=(count, 3))
    return directions / np.linalg.norm(directions, axis=1, keepdims=True)


def lidar_directions(beams: int, azimuth_steps: int, elevation_deg=(-24.8, 2.0)) -> np.ndarray:
    """HDL-64-like beam pattern (elevation range of KITTI's Velodyne): f64[beams * steps, 3]."""
    elevation = np.radians(np.linspace(elevation_deg[0], elevation_deg[1], beams))
    azimuth = np.linspace(0.0, 2 * np.pi, azimuth_steps, endpoint=False)
    elevation, azimuth = np.meshgrid(elevation, azimuth, indexing="ij")
    return np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                     np.sin(elevation)], axis=-1).reshape(-1, 3)


def scan(intersector, origin: np.ndarray, directions: np.ndarray, max_range_m: float,
         rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Hit points f64[n, 3] of rays from one origin, within max_range, with range noise, and
    the triangle i64[n] each ray hit (for the point colours, `synthetic_render.surface_colours`)."""
    triangles, points = synthetic_render.cast(intersector, origin, directions)
    hit = triangles >= 0
    ranges = np.linalg.norm(points[hit] - origin, axis=1)
    keep = ranges < max_range_m
    noisy = ranges[keep] + rng.normal(0.0, RANGE_NOISE_M, keep.sum())
    return origin + directions[hit][keep] * noisy[:, None], triangles[hit][keep]


def indoor_map(scene: synthetic_scene.Scene, intersector, rng: np.random.Generator,
               rays_per_m2: float) -> tuple[np.ndarray, np.ndarray]:
    """Panoramic scans from stations in every room (one per ~20 m2 of floor, 1.2-1.8 m high).

    rays_per_m2: rays per m2 of the room's floor, spread over its stations (map size control).
    Returns (points f64[N, 3], hit triangle i64[N]).
    """
    clouds = []
    for room in scene.rooms:
        x0, y0, x1, y1 = room.rect
        floor_area = (x1 - x0) * (y1 - y0)
        stations = max(1, int(round(floor_area / 20.0)))
        for _ in range(stations):
            for _attempt in range(100):
                xy = rng.uniform([x0, y0], [x1, y1])
                if synthetic_views.is_free(room, xy):
                    break
            origin = np.array([xy[0], xy[1], rng.uniform(1.2, 1.8)])
            rays = int(rays_per_m2 * floor_area / stations)
            clouds.append(scan(intersector, origin, sphere_directions(rays, rng), 30.0, rng))
    return _concatenate(clouds)


def street_map(scene: synthetic_scene.Scene, intersector, rng: np.random.Generator,
               beams: int, azimuth_steps: int, every_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Scans of a roof-mounted LiDAR (1.73 m, as on KITTI's car) every `every_m` along the lane."""
    x0, y0, x1, y1 = scene.rooms[0].rect
    directions = lidar_directions(beams, azimuth_steps)
    clouds = []
    for x in np.arange(x0, x1, every_m):
        origin = np.array([x, -1.6 + rng.normal(0, 0.2), 1.73])
        clouds.append(scan(intersector, origin, directions, 80.0, rng))
    return _concatenate(clouds)


def _concatenate(scans: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """(points, triangles) of several scans, one after the other."""
    return np.concatenate([s[0] for s in scans]), np.concatenate([s[1] for s in scans])
