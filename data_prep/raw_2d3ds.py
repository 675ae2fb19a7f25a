"""Readers of the raw 2D-3D-S layout (`area_N/data/{rgb,pose,depth}`), the pose json convention,
the area_5b alignment and depth back-projection (docs/design.md section 4).

Areas are numbered as in the official preprocessing: "1".."6", with area 5 = area_5a + area_5b
(in that order). Pose json: camera->world rotation Rz(psi) Ry(theta) Rx(phi) diag(1, -1, -1)
with (phi, theta, psi) = final_camera_rotation, translation camera_location; T_cw = inverse.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from data_prep import common
from data_prep.prepare_runtime import PreparationError

AREA_FOLDERS = {"1": ("area_1",), "2": ("area_2",), "3": ("area_3",), "4": ("area_4",),
                "5": ("area_5a", "area_5b"), "6": ("area_6",)}
DEPTH_SCALE = 512.0  # depth png: uint16 metres * 512
DEPTH_MISSING = 65535

# area_5b was captured in its own frame (alexsax/2D-3D-Semantics issue #40). The published fix
# aligns its mesh to area_5a in the y-up mesh frame: x' = -z - 4.09703582, y' = y + 3.27508322e-4,
# z' = x - 6.22617759. In the z-up frame of the poses and of S3DIS (mesh (x, y, z) = (x, z, -y))
# this is a -90 degree turn about z: x' = y - 4.09703582, y' = -x + 6.22617759, z' = z + 3.275e-4,
# the same turn and offsets (to 2 cm) as DeepViewAgg's manual calibration of the 5b poses.
AREA_5B_TO_AREA_5 = np.array([[0.0, 1.0, 0.0, -4.09703582],
                              [-1.0, 0.0, 0.0, 6.22617759],
                              [0.0, 0.0, 1.0, 3.27508322e-4],
                              [0.0, 0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class View:
    """One rgb image with its pose (world -> camera, after any area fix) and intrinsics."""

    area: str
    folder: str
    name: str  # rgb file stem, e.g. camera_<uuid>_office_1_frame_3_domain_rgb
    rgb_path: Path
    depth_path: Path
    pose_cw: np.ndarray  # f64[4, 4]
    K: np.ndarray  # f64[3, 3]


def euler_to_rotation(phi: float, theta: float, psi: float) -> np.ndarray:
    """Rz(psi) Ry(theta) Rx(phi) (the 2D-3D-S `final_camera_rotation` order)."""
    cx, sx, cy, sy, cz, sz = (math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta),
                              math.cos(psi), math.sin(psi))
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _field(pose: dict, key: str, shape: tuple, path: Path) -> np.ndarray:
    if key not in pose:
        raise PreparationError(f"{path}: missing key {key!r}")
    try:
        value = np.array(pose[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise PreparationError(f"{path}: {key!r} is not numeric") from None
    if value.shape != shape or not np.isfinite(value).all():
        raise PreparationError(f"{path}: {key!r} must be {'x'.join(map(str, shape))} finite numbers, "
                               f"got shape {list(value.shape)}")
    return value


def read_pose_json(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(T_cw f64[4, 4], K f64[3, 3]) of a `*_domain_pose.json`."""
    try:
        pose = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as error:
        raise PreparationError(f"cannot read {path}: {error}") from None
    except json.JSONDecodeError as error:
        raise PreparationError(f"{path}:{error.lineno}: invalid json ({error.msg})") from None
    if not isinstance(pose, dict):
        raise PreparationError(f"{path}: expected a json object")
    K = _field(pose, "camera_k_matrix", (3, 3), path)
    location = _field(pose, "camera_location", (3,), path)
    angles = _field(pose, "final_camera_rotation", (3,), path)
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise PreparationError(f"{path}: camera_k_matrix needs positive focal lengths")
    camera_to_world = np.eye(4)
    camera_to_world[:3, :3] = euler_to_rotation(*angles) @ np.diag([1.0, -1.0, -1.0])
    camera_to_world[:3, 3] = location
    return np.linalg.inv(camera_to_world), K


def area_views(data_path: Path, area: str, fix_area_5b: bool) -> list[View]:
    """All views of an area in official order (folders in order, pose files sorted)."""
    views = []
    for folder in AREA_FOLDERS[area]:
        data_dir = data_path / folder / "data"
        for sub in ("pose", "rgb"):
            if not (data_dir / sub).is_dir():
                raise PreparationError(f"missing folder: {data_dir / sub}")
        for pose_path in sorted((data_dir / "pose").glob("*.json")):
            if not pose_path.name.endswith("pose.json"):
                continue
            rgb_path = data_dir / "rgb" / (pose_path.name[: -len("pose.json")] + "rgb.png")
            if not rgb_path.is_file():
                continue  # the official reader keeps only poses with an rgb image
            try:
                common.group_key_2d3ds(rgb_path.name)
            except ValueError as error:
                raise PreparationError(f"{rgb_path}: {error}") from None
            pose_cw, K = read_pose_json(pose_path)
            if folder == "area_5b" and fix_area_5b:
                pose_cw = pose_cw @ np.linalg.inv(AREA_5B_TO_AREA_5)
            depth_path = data_dir / "depth" / (pose_path.name[: -len("pose.json")] + "depth.png")
            views.append(View(area, folder, rgb_path.name[:-4], rgb_path, depth_path, pose_cw, K))
    if not views:
        raise PreparationError(f"area {area}: no rgb image with a pose under "
                               f"{', '.join(str(data_path / f / 'data') for f in AREA_FOLDERS[area])}")
    return views


def read_depth(path: Path, image_hw: tuple[int, int]) -> np.ndarray:
    """Depth in metres f64[H, W], NaN where missing (65535)."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise PreparationError(f"cannot read depth image {path} (missing or not an image)")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise PreparationError(f"{path}: depth must be a single-channel uint16 png, got {raw.dtype}{list(raw.shape)}")
    if raw.shape != tuple(image_hw):
        raise PreparationError(f"{path}: depth is {raw.shape[0]}x{raw.shape[1]}, the image "
                               f"{image_hw[0]}x{image_hw[1]}")
    depth = raw.astype(np.float64) / DEPTH_SCALE
    depth[raw == DEPTH_MISSING] = np.nan
    return depth


def read_rgb(path: Path, image_hw: tuple[int, int]) -> np.ndarray:
    """Colour image u8[H, W, 3], RGB order (OpenCV reads BGR; an alpha channel is dropped)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise PreparationError(f"cannot read image {path} (missing or not an image)")
    if bgr.shape[:2] != tuple(image_hw):
        raise PreparationError(f"{path}: image is {bgr.shape[0]}x{bgr.shape[1]}, expected {image_hw[0]}x{image_hw[1]}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def backproject_depth(depth: np.ndarray, pose_cw: np.ndarray, K: np.ndarray, max_depth: float,
                      return_mask: bool = False):
    """World points f64[n, 3] of the pixels with 0 < depth < max_depth (pixel centres at
    integer coordinates, as the official back-projection), in row-major pixel order; with
    return_mask also bool[H, W], those pixels (so `image[mask]` is their colours, row by row)."""
    height, width = depth.shape
    v, u = np.mgrid[0:height, 0:width]
    keep = np.isfinite(depth) & (depth > 0) & (depth < max_depth)
    z = depth[keep]
    cam = np.stack([(u[keep] - K[0, 2]) / K[0, 0] * z, (v[keep] - K[1, 2]) / K[1, 1] * z, z], axis=1)
    camera_to_world = np.linalg.inv(pose_cw)
    points = cam @ camera_to_world[:3, :3].T + camera_to_world[:3, 3]
    return (points, keep) if return_mask else points
