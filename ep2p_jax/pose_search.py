"""Pose search over the classifier's patch distributions (host side, NumPy + OpenCV).

The point-to-patch classifier gives every map point a distribution q_i over the P + 1 classes
(0 = not in the image, j >= 1 = patch j). A camera pose T puts each point in one class c_i(T) (the
patch its projection falls in, or 0), so the pose's log-likelihood is sum_i log(q_i(c_i(T)) + eps):
it reads every point's whole distribution (the right patch is often second or fifth), not only its
argmax. `search_pose` draws minimal-sample hypotheses (AP3P on four points at their most probable
patch centres, points drawn by match confidence), keeps the most likely, then refines it by rounds of
matching guided by the current pose (each point's patch chosen by q and by the distance of the patch
centre from its projection, with a shrinking radius) and a re-solve, keeping a round's pose only when
it is more likely.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

OUTLIER_MASS = 1e-3  # eps: a point's likelihood never falls below this (occlusion, clutter)
SCORING_POINTS = 1024  # every hypothesis is scored on this many points first ...
SHORTLIST = 32  # ... and the most likely SHORTLIST on all
GUIDED_SIGMAS_PX = (24.0, 16.0, 12.0, 8.0, 8.0, 8.0)


class SearchResult(NamedTuple):
    pose: np.ndarray  # f64[4, 4] T_cw, NaN when no hypothesis could be solved
    log_likelihood: float  # of `pose` (-inf when it failed)
    hypotheses: int  # solved minimal samples


def point_classes(poses: np.ndarray, x3d: np.ndarray, K: np.ndarray, image_hw: tuple[int, int], stride: int,
                  grid_hw: tuple[int, int]) -> np.ndarray:
    """The class i64[H, N] (0 = not in the image, else 1 + row * Pw + col) of each point f[N, 3] under
    each pose f[H, 4, 4] (T_cw); pixels at (u, v) belong to patch (v // stride, u // stride)."""
    poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    hypotheses = len(poses)  # one GEMM [3 H, 3] x [3, N] (a batched 3 x 3 matmul is slower)
    cam = (poses[:, :3, :3].reshape(-1, 3) @ np.asarray(x3d, np.float64).T).reshape(hypotheses, 3, -1) + poses[:, :3, 3:]
    z = cam[:, 2]
    safe = np.where(z > 1e-3, z, 1.0)
    u = K[0, 0] * cam[:, 0] / safe + K[0, 2]
    v = K[1, 1] * cam[:, 1] / safe + K[1, 2]
    height, width = image_hw
    inside = (z > 1e-3) & (u >= 0) & (v >= 0) & (u < min(width, grid_hw[1] * stride)) & (v < min(height, grid_hw[0] * stride))
    col = np.clip(np.floor(u / stride), 0, grid_hw[1] - 1).astype(np.int64)
    row = np.clip(np.floor(v / stride), 0, grid_hw[0] - 1).astype(np.int64)
    return np.where(inside, 1 + row * grid_hw[1] + col, 0)


def log_likelihood(poses: np.ndarray, x3d: np.ndarray, log_q: np.ndarray, K: np.ndarray, image_hw: tuple[int, int],
                   stride: int, grid_hw: tuple[int, int], outlier_mass: float = OUTLIER_MASS) -> np.ndarray:
    """sum_i log(q_i(c_i(T)) + eps) for each pose f[H, 4, 4]: f64[H]. log_q f[N, 1 + P] (log-probabilities)."""
    classes = point_classes(poses, x3d, K, image_hw, stride, grid_hw)
    picked = np.take_along_axis(np.asarray(log_q, np.float64)[None], classes[..., None], axis=2)[..., 0]
    return np.logaddexp(picked, np.log(outlier_mass)).sum(axis=1)


def _solve(x3d: np.ndarray, x2d: np.ndarray, K: np.ndarray, flags: int) -> np.ndarray | None:
    try:
        ok, rvec, tvec = cv2.solvePnP(x3d, x2d, K, None, flags=flags)
    except cv2.error:
        return None
    if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return None
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(rvec)[0]
    pose[:3, 3] = tvec.reshape(3)
    return pose


def _robust_solve(x3d: np.ndarray, x2d: np.ndarray, K: np.ndarray, threshold_px: float, seed: int) -> np.ndarray | None:
    """EPnP + RANSAC, then Levenberg-Marquardt on the inliers: T_cw f64[4, 4] or None."""
    if len(x3d) < 6:
        return None
    cv2.setRNGSeed(seed)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(x3d, x2d, K, None, iterationsCount=200, reprojectionError=threshold_px,
                                                 confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inliers is None or len(inliers) < 6:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(x3d[inliers[:, 0]], x2d[inliers[:, 0]], K, None, rvec, tvec)
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(rvec)[0]
    pose[:3, 3] = tvec.reshape(3)
    return pose


def search_pose(x3d: np.ndarray, log_q: np.ndarray, K: np.ndarray, image_hw: tuple[int, int], stride: int,
                grid_hw: tuple[int, int], *, hypotheses: int = 2000, candidates: int = 256, seed: int = 0,
                refine: bool = True, outlier_mass: float = OUTLIER_MASS) -> SearchResult:
    """The most likely pose T_cw of a camera K f[3, 3] given the points f[N, 3] and their class
    log-probabilities log_q f[N, 1 + P] (see the module docstring). `candidates`: the points with the
    most probable best patch, from which minimal samples are drawn (weighted by that probability)."""
    x3d = np.ascontiguousarray(x3d, np.float64)
    log_q = np.asarray(log_q, np.float64)
    K = np.asarray(K, np.float64)
    rows, cols = np.meshgrid(np.arange(grid_hw[0]), np.arange(grid_hw[1]), indexing="ij")
    centres = np.stack([cols.reshape(-1), rows.reshape(-1)], -1) * stride + (stride - 1) / 2.0  # f[P, 2]
    best_patch = np.argmax(log_q[:, 1:], axis=1)
    confidence = np.exp(np.max(log_q[:, 1:], axis=1))
    pool = np.argsort(-confidence, kind="stable")[:candidates]
    rng = np.random.default_rng(seed)
    if len(pool) < 4:
        return SearchResult(np.full((4, 4), np.nan), -np.inf, 0)
    weight = confidence[pool] / confidence[pool].sum()
    poses = []
    for _ in range(hypotheses):
        chosen = pool[rng.choice(len(pool), 4, replace=False, p=weight)]
        pose = _solve(x3d[chosen], centres[best_patch[chosen]], K, cv2.SOLVEPNP_AP3P)
        if pose is not None:
            poses.append(pose)
    if not poses:
        return SearchResult(np.full((4, 4), np.nan), -np.inf, 0)
    poses = np.stack(poses)
    # every hypothesis on a random subset of the points, the most likely SHORTLIST on all of them
    subset = rng.choice(len(x3d), min(len(x3d), SCORING_POINTS), replace=False)
    rough = log_likelihood(poses, x3d[subset], log_q[subset], K, image_hw, stride, grid_hw, outlier_mass)
    shortlist = poses[np.argsort(-rough)[:SHORTLIST]]
    scores = log_likelihood(shortlist, x3d, log_q, K, image_hw, stride, grid_hw, outlier_mass)
    best = int(np.argmax(scores))
    pose, score = shortlist[best], float(scores[best])
    if refine:
        log_patch = log_q[:, 1:]
        for round_index, sigma in enumerate(GUIDED_SIGMAS_PX):
            cam = x3d @ pose[:3, :3].T + pose[:3, 3]
            z = cam[:, 2]
            uv = np.where(z[:, None] > 1e-3, (cam[:, :2] / np.where(z > 1e-3, z, 1.0)[:, None]) * K[[0, 1], [0, 1]]
                          + K[:2, 2], 1e6)
            keep = (z > 1e-3) & (log_q[:, 0] < np.log(0.9))  # not surely out of the image
            distance2 = ((uv[keep, None, :] - centres[None]) ** 2).sum(-1)
            # mean shift: each point's patch distribution, windowed around its projection, gives the
            # mean of the patch centres (sub-patch positions; a mode of q smoothed by sigma at the fixed point)
            weight = np.exp(log_patch[keep] - distance2 / (2.0 * sigma ** 2)
                            - np.max(log_patch[keep] - distance2 / (2.0 * sigma ** 2), axis=1, keepdims=True))
            target = (weight @ centres) / weight.sum(1, keepdims=True)
            candidate = _robust_solve(x3d[keep], target, K, max(sigma / 2.0, 6.0), seed + round_index)
            if candidate is None:
                continue
            candidate_score = float(log_likelihood(candidate[None], x3d, log_q, K, image_hw, stride, grid_hw,
                                                   outlier_mass)[0])
            if candidate_score > score:
                pose, score = candidate, candidate_score
        pose, score = _local_search(pose, score, x3d, log_q, K, image_hw, stride, grid_hw, outlier_mass, rng)
    return SearchResult(pose, score, len(poses))


LOCAL_ROUNDS = 10  # random perturbations of the camera, shrinking from 0.2 m / 2 deg by half every 2 rounds
LOCAL_SAMPLES = 64


def _local_search(pose, score, x3d, log_q, K, image_hw, stride, grid_hw, outlier_mass, rng):
    """Hill climbing on the (piecewise constant) likelihood: each round tries LOCAL_SAMPLES small
    motions of the camera and keeps the best when it is more likely."""
    for round_index in range(LOCAL_ROUNDS):
        scale = 0.5 ** (round_index // 2)
        rotvecs = rng.normal(size=(LOCAL_SAMPLES, 3)) * np.deg2rad(2.0) * scale
        shifts = rng.normal(size=(LOCAL_SAMPLES, 3)) * 0.2 * scale
        moves = np.tile(np.eye(4), (LOCAL_SAMPLES, 1, 1))
        moves[:, :3, :3] = [cv2.Rodrigues(r)[0] for r in rotvecs]
        moves[:, :3, 3] = shifts
        candidates = moves @ pose
        scores = log_likelihood(candidates, x3d, log_q, K, image_hw, stride, grid_hw, outlier_mass)
        best = int(np.argmax(scores))
        if scores[best] > score:
            pose, score = candidates[best], float(scores[best])
    return pose, score
