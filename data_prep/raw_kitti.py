"""Readers of the raw KITTI odometry layout: `sequences/XX/{image_K,velodyne,calib.txt,times.txt}`
and `poses/XX.txt`, validated line by line, and the official pose conventions (docs/design.md 4).

World = LiDAR frame 0. Camera-k extrinsic (LiDAR -> camera k) = [I | P_k[:, 3] / P_k[0, 0]] Tr,
as in the official preprocessing (all three rows divided by fx: its approximation, kept).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from data_prep.prepare_runtime import PreparationError

CALIB_KEYS = ("P0", "P1", "P2", "P3", "Tr")
ROTATION_TOLERANCE = 1e-4  # poses are stored with ~7 significant digits


@dataclass(frozen=True)
class KittiSequence:
    """One sequence, frames in time order; poses world (= LiDAR frame 0) based.

    image_paths/scan_paths: [N]; times: f64[N] seconds; lidar_to_world: f64[N, 4, 4];
    image_poses_cw: f64[N, 4, 4] world -> camera k; K: f64[3, 3] of camera k.
    """

    name: str
    image_paths: list
    scan_paths: list
    times: np.ndarray
    lidar_to_world: np.ndarray
    image_poses_cw: np.ndarray
    K: np.ndarray


def _numbers(tokens, path, line_number, expected: int) -> np.ndarray:
    if len(tokens) != expected:
        raise PreparationError(f"{path}:{line_number}: expected {expected} numbers, got {len(tokens)}")
    try:
        values = np.array([float(token) for token in tokens], dtype=np.float64)
    except ValueError:
        bad = next(token for token in tokens if not _is_float(token))
        raise PreparationError(f"{path}:{line_number}: bad number {bad!r}") from None
    if not np.isfinite(values).all():
        raise PreparationError(f"{path}:{line_number}: non-finite number")
    return values


def _is_float(token: str) -> bool:
    try:
        float(token)
        return True
    except ValueError:
        return False


def _read_lines(path: Path) -> list[str]:
    """Lines of a text file; trailing blank lines are dropped, inner blank lines kept (errors)."""
    if not path.is_file():
        raise PreparationError(f"missing file: {path}")
    try:
        lines = path.read_text(encoding="ascii").splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise PreparationError(f"cannot read {path}: {error}") from None
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise PreparationError(f"{path}: file is empty")
    return lines


def read_calib(path: Path) -> dict[str, np.ndarray]:
    """`KEY: 12 numbers` lines -> {key: f64[3, 4]}; P0..P3 and Tr are required."""
    calib = {}
    for number, line in enumerate(_read_lines(path), start=1):
        if not line.strip():
            raise PreparationError(f"{path}:{number}: blank line (expected 'KEY: 12 numbers')")
        key, colon, rest = line.partition(":")
        key = key.strip()
        if not colon or not key:
            raise PreparationError(f"{path}:{number}: expected 'KEY: 12 numbers', got {line[:40]!r}")
        if key in calib:
            raise PreparationError(f"{path}:{number}: duplicate key {key!r}")
        calib[key] = _numbers(rest.split(), path, number, 12).reshape(3, 4)
    missing = [key for key in CALIB_KEYS if key not in calib]
    if missing:
        raise PreparationError(f"{path}: missing calibration keys {missing} (need {list(CALIB_KEYS)})")
    for key in CALIB_KEYS[:4]:
        if not calib[key][0, 0] > 0:
            raise PreparationError(f"{path}: {key} must have a positive focal length, got {calib[key][0, 0]}")
    return calib


def _homogeneous(matrix34: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3] = matrix34
    return out


def camera_extrinsic(calib: dict, camera_idx: int) -> np.ndarray:
    """LiDAR -> camera k, f64[4, 4] = [I | P_k[:, 3] / P_k[0, 0]] Tr (official rule)."""
    projection = calib[f"P{camera_idx}"]
    shift = np.eye(4)
    shift[:3, 3] = projection[:, 3] / projection[0, 0]
    return shift @ _homogeneous(calib["Tr"])


def read_poses(path: Path, expected: int) -> np.ndarray:
    """KITTI ground truth: one 3x4 row-major camera-0 -> world (camera-0 frame 0) per line."""
    lines = _read_lines(path)
    if len(lines) != expected:
        raise PreparationError(f"{path}: {len(lines)} poses but the sequence has {expected} frames")
    poses = np.empty((len(lines), 4, 4))
    for number, line in enumerate(lines, start=1):
        poses[number - 1] = _homogeneous(_numbers(line.split(), path, number, 12).reshape(3, 4))
        rotation = poses[number - 1, :3, :3]
        error = np.abs(rotation.T @ rotation - np.eye(3)).max()
        if error > ROTATION_TOLERANCE or np.linalg.det(rotation) <= 0:
            raise PreparationError(f"{path}:{number}: not a rigid pose (max |R^T R - I| = {error:.1e})")
    return poses


def read_times(path: Path) -> np.ndarray:
    lines = _read_lines(path)
    times = np.array([_numbers(line.split(), path, number, 1)[0]
                      for number, line in enumerate(lines, start=1)])
    if np.any(np.diff(times) < 0):
        bad = int(np.flatnonzero(np.diff(times) < 0)[0]) + 2
        raise PreparationError(f"{path}:{bad}: timestamps must not decrease")
    return times


def read_velodyne(path: Path) -> np.ndarray:
    """Scan points f64[n, 3] in the LiDAR frame (float32 x, y, z, reflectance records)."""
    try:
        size = path.stat().st_size
        if size % 16:
            raise PreparationError(f"{path}: {size} bytes is not a whole number of float32 (x, y, z, r) records")
        records = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    except OSError as error:
        raise PreparationError(f"cannot read {path}: {error}") from None
    if not np.isfinite(records[:, :3]).all():
        raise PreparationError(f"{path}: non-finite coordinates")
    return records[:, :3].astype(np.float64)


def _frame_files(folder: Path, suffix: str) -> list[Path]:
    if not folder.is_dir():
        raise PreparationError(f"missing folder: {folder}")
    return sorted(path for path in folder.iterdir() if path.suffix == suffix)


def load_sequence(data_path: Path, name: str, camera_idx: int) -> KittiSequence:
    """Read and cross-check one sequence's files; every count must agree."""
    sequence_dir = data_path / "sequences" / name
    if not sequence_dir.is_dir():
        raise PreparationError(f"missing folder: {sequence_dir}")
    images = _frame_files(sequence_dir / f"image_{camera_idx}", ".png")
    scans = _frame_files(sequence_dir / "velodyne", ".bin")
    times = read_times(sequence_dir / "times.txt")
    if not (len(images) == len(scans) == len(times)):
        raise PreparationError(f"{sequence_dir}: {len(images)} images in image_{camera_idx}, {len(scans)} "
                               f"velodyne scans and {len(times)} times must be equal")
    for image, scan in zip(images, scans):
        if image.stem != scan.stem:
            raise PreparationError(f"{sequence_dir}: image {image.name} has no scan of the same frame "
                                   f"(found {scan.name})")
    calib = read_calib(sequence_dir / "calib.txt")
    camera0_to_world0 = read_poses(data_path / "poses" / f"{name}.txt", len(times))
    # Official: world->LiDAR_i = inv(E_0) inv(pose_i); re-based on LiDAR frame 0.
    world_to_lidar = np.linalg.inv(camera_extrinsic(calib, 0)) @ np.linalg.inv(camera0_to_world0)
    lidar0_to_lidar = world_to_lidar @ np.linalg.inv(world_to_lidar[0])
    image_poses_cw = camera_extrinsic(calib, camera_idx) @ lidar0_to_lidar
    return KittiSequence(name, images, scans, times, np.linalg.inv(lidar0_to_lidar), image_poses_cw,
                         calib[f"P{camera_idx}"][:, :3].copy())


def select_by_chord(centres: np.ndarray, spacing_m: float) -> list[int]:
    """Official KITTI image rule: keep frame 0, then each frame whose camera centre is at least
    spacing_m (straight line) from the last kept one. centres: f[N, 3] -> kept indices.

    Not `common.select_by_distance` (arc length): summed steps also grow while the car stands
    still with jittering poses, which the official straight-line rule does not count.
    """
    kept = []
    for index, centre in enumerate(np.asarray(centres, dtype=np.float64)):
        if not kept or np.linalg.norm(centre - centres[kept[-1]]) >= spacing_m:
            kept.append(index)
    return kept
