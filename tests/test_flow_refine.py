"""ep2p_jax.flow_refine against independent references: a brute-force depth test and nearest-point drawing
(pixel loops), exact ray casting in a box room with an obstacle, a known image shift, exact
correspondences through outliers, and the whole refinement on an analytically rendered, lit room."""

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from ep2p_jax import database, flow_refine, geometry, localize
from _box_scene import BoxScene, look_at_pose

ROOM = BoxScene((0.0, 0.0, 0.0), (8.0, 6.0, 3.0), (((4.5, 2.4, 0.0), (5.3, 3.2, 2.2)),))
K = np.array([[60.0, 0.0, 63.5], [0.0, 60.0, 47.5], [0.0, 0.0, 1.0]])
HW = (96, 128)
TRUTH = look_at_pose((1.5, 2.0, 1.4), (1.0, 0.35, -0.05))
GAIN, OFFSET = np.array([0.7, 0.9, 0.6]), np.array([20.0, -10.0, 35.0])  # the query's lighting per channel


def colour_field(world: np.ndarray) -> np.ndarray:
    """A world-anchored texture (periods of 0.3-0.6 m) as RGB in 40-215: f64[N, 3]."""
    x, y, z = world[:, 0], world[:, 1], world[:, 2]
    field = np.stack([np.sin(11.0 * x + 7.0 * z) + np.sin(13.0 * y - 5.0 * z),
                      np.cos(9.0 * y - 12.0 * x) + np.sin(17.0 * z + 3.0 * x),
                      np.sin(10.0 * z + 14.0 * y + 4.0 * x) + np.cos(8.0 * x - 15.0 * y)], 1)
    return 127.5 + 43.75 * field


def render(pose: np.ndarray) -> np.ndarray:
    """The room's texture seen from `pose` at every pixel (exact ray casting), lit: u8[H, W, 3]."""
    depth = ROOM.render_depth(pose, K, HW)
    v, u = np.mgrid[0:HW[0], 0:HW[1]]
    camera = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1) * depth[..., None]
    world = (camera.reshape(-1, 3) - pose[:3, 3]) @ pose[:3, :3]
    return np.clip(np.round(colour_field(world) * GAIN + OFFSET), 0, 255).astype(np.uint8).reshape(*HW, 3)


def perturbed(pose: np.ndarray, metres: float, degrees: float, rng) -> np.ndarray:
    """`pose` with its centre moved by `metres` and turned by `degrees`, in random directions."""
    axis, direction = rng.normal(size=3), rng.normal(size=3)
    turn = cv2.Rodrigues(np.deg2rad(degrees) * axis / np.linalg.norm(axis))[0]
    centre = -pose[:3, :3].T @ pose[:3, 3] + metres * direction / np.linalg.norm(direction)
    out = np.eye(4)
    out[:3, :3] = turn @ pose[:3, :3]
    out[:3, 3] = -out[:3, :3] @ centre
    return out


@pytest.fixture(scope="module")
def scene():
    points = ROOM.sample_surface(400.0, np.random.default_rng(0))
    return points, colour_field(points), render(TRUTH)


def test_render_points_follows_the_depth_test_and_draws_the_nearest_point(scene):
    points, colours, _ = scene
    pose = perturbed(TRUTH, 0.2, 3.0, np.random.default_rng(1))
    got = flow_refine.render_points(points, colours, pose, K, HW)
    # brute force: per pixel the nearest depth, the opening by explicit windows, the test per point
    camera = points @ pose[:3, :3].T + pose[:3, 3]
    z = camera[:, 2]
    uv = camera[:, :2] / np.where(z > 1e-3, z, 1.0)[:, None] * K[[0, 1], [0, 1]] + K[[0, 1], [2, 2]]
    pix = np.round(uv).astype(int)
    inside = (z > 1e-3) & (pix[:, 0] >= 0) & (pix[:, 0] < HW[1]) & (pix[:, 1] >= 0) & (pix[:, 1] < HW[0])
    depth = np.full(HW, np.inf)
    for i in np.flatnonzero(inside):
        depth[pix[i, 1], pix[i, 0]] = min(depth[pix[i, 1], pix[i, 0]], z[i])
    r = flow_refine.DEPTH_WINDOW_PX // 2
    eroded = np.array([[depth[max(0, v - r):v + r + 1, max(0, u - r):u + r + 1].min() for u in range(HW[1])]
                       for v in range(HW[0])])
    opened = np.array([[eroded[max(0, v - r):v + r + 1, max(0, u - r):u + r + 1].max() for u in range(HW[1])]
                       for v in range(HW[0])])
    seen = [i for i in np.flatnonzero(inside)
            if z[i] <= opened[pix[i, 1], pix[i, 0]] * (1 + flow_refine.DEPTH_SLACK) + flow_refine.DEPTH_MARGIN_M]
    np.testing.assert_array_equal(np.sort(got.seen), np.array(seen))
    np.testing.assert_allclose(got.uv, uv[got.seen], atol=1e-9)
    # the obstacle hides part of the far wall: hidden points (by exact ray casting) are not seen
    centre = -pose[:3, :3].T @ pose[:3, 3]
    rays = points - centre
    distance = np.linalg.norm(rays, axis=1)
    hidden = inside & (ROOM.cast(centre, rays / distance[:, None]) < distance - 0.05)
    assert hidden.sum() > 500 and np.isin(np.flatnonzero(hidden), got.seen).mean() < 0.03
    # the pixels of the seen points' squares are the covered ones, each with the colour of the nearest point
    # whose own pixel it is, else of the nearest whose square covers it
    s = flow_refine.SPLAT_RADIUS_PX
    nearest, key = {}, {}
    for i in seen:
        for v in range(pix[i, 1] - s, pix[i, 1] + s + 1):
            for u in range(pix[i, 0] - s, pix[i, 0] + s + 1):
                rank = (max(abs(v - pix[i, 1]), abs(u - pix[i, 0])) > 0, z[i])
                if 0 <= v < HW[0] and 0 <= u < HW[1] and ((v, u) not in nearest or rank < key[(v, u)]):
                    nearest[(v, u)], key[(v, u)] = i, rank
    covered = np.zeros(HW, bool)
    covered[tuple(np.array(list(nearest)).T)] = True
    np.testing.assert_array_equal(got.covered, covered)
    pixels = np.array(list(nearest))
    want = np.round(colours[list(nearest.values())]).astype(np.uint8)
    np.testing.assert_array_equal(got.image[pixels[:, 0], pixels[:, 1]], want)


def test_flow_at_reads_a_known_shift():
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (96, 128)).astype(np.float32), (0, 0), 2.5)
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    shift = np.array([3.4, -2.2])
    moved = cv2.warpAffine(texture, np.array([[1, 0, shift[0]], [0, 1, shift[1]]], np.float32), (128, 96),
                           flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    uv = rng.uniform([20, 20], [108, 76], (200, 2))
    flow = flow_refine.flow_at(texture, moved, uv)
    assert np.median(np.linalg.norm(flow - shift, axis=1)) < 0.2, np.median(flow, 0)


def test_solve_from_flow_recovers_the_pose_through_outliers():
    rng = np.random.default_rng(4)
    x3d = rng.uniform([-3, -2, 3], [3, 2, 9], (400, 3))
    pose = perturbed(np.eye(4), 0.5, 10.0, rng)
    uv, _ = (np.asarray(a, np.float64) for a in geometry.project(x3d, pose, K))
    uv[:120] = rng.uniform(0, 127, (120, 2))  # 30 % gross outliers
    found, inliers = flow_refine.solve_from_flow(x3d, uv, K, 2.0)
    metres, degrees = flow_refine.pose_step(found, pose)
    assert metres < 1e-4 and degrees < 1e-3 and 275 <= inliers <= 285
    assert flow_refine.solve_from_flow(x3d[:5], uv[:5], K, 2.0) == (None, 0)
    assert flow_refine.pose_step(pose, pose) == pytest.approx((0.0, 0.0), abs=1e-5)


def test_refine_pose_converges_on_a_lit_room_and_leaves_what_it_cannot_refine(scene):
    points, colours, image = scene
    rng = np.random.default_rng(5)
    for metres, degrees in ((0.15, 3.0), (0.3, 4.0)):
        start = perturbed(TRUTH, metres, degrees, rng)
        out = flow_refine.refine_pose(start, points, colours, image, K, rounds=3)
        error = flow_refine.pose_step(out.pose, TRUTH)
        assert out.rounds >= 2 and out.inlier_fraction > 0.5 and error[0] < 0.04 and error[1] < 0.3, (out, error)
    start = perturbed(TRUTH, 0.15, 3.0, rng)
    assert flow_refine.refine_pose(start, points, colours, image, K, rounds=0).pose is not None
    np.testing.assert_array_equal(flow_refine.refine_pose(start, points, colours, image, K, rounds=0).pose, start)
    failed = np.full((4, 4), np.nan)
    out = flow_refine.refine_pose(failed, points, colours, image, K, rounds=3)
    assert out.rounds == 0 and np.isnan(out.pose).all()
    far = perturbed(TRUTH, 0.0, 150.0, rng)  # looking away from the room's texture it was given
    out = flow_refine.refine_pose(far, points[:20], colours[:20], image, K, rounds=3)
    assert out.rounds == 0
    np.testing.assert_array_equal(out.pose, far)
    with pytest.raises(ValueError, match="image must be u8"):
        flow_refine.refine_pose(start, points, colours, image.astype(np.float32), K, rounds=1)
    with pytest.raises(ValueError, match="colours must be"):
        flow_refine.refine_pose(start, points, colours[:, :2], image, K, rounds=1)


def test_localize_refines_the_anchor_frame_estimate_on_the_retrieved_points(scene):
    """localize.flow_refined gathers the retrieved submaps' points into the anchor frame, their colours from
    [-1, 1] to 0-255 and the query from [-1, 1] to u8, then calls refine_pose: the same pose as that call on
    the world points with the world pose, moved into the anchor frame."""
    import os

    from ep2p_jax import config as config_lib

    points, colours, image = scene
    config = config_lib.load_config_file(os.path.join(os.path.dirname(__file__), "..", "experiments", "tiny.py"))
    config.eval.flow_refine_rounds = 2
    halves = np.array_split(np.random.default_rng(6).permutation(len(points)), 2)
    budget = max(len(h) for h in halves) + 7
    centroids = np.array([points[h].mean(0) for h in halves])
    local = np.zeros((2, budget, 3), np.float32)
    rgb = np.zeros((2, budget, 3), np.float16)
    valid = np.zeros((2, budget), bool)
    for s, h in enumerate(halves):
        local[s, :len(h)], valid[s, :len(h)] = points[h] - centroids[s], True
        rgb[s, :len(h)] = colours[h] / 127.5 - 1.0
    dim = 4
    db = database.DatabaseArrays(
        jnp.asarray(local), jnp.asarray(valid), jnp.zeros((2, budget, dim), jnp.float16), jnp.zeros((2, 8)),
        jnp.asarray(centroids, jnp.float32), jnp.asarray(centroids - centroids.astype(np.float32), jnp.float32),
        jnp.zeros((2, 0, 1), jnp.float16), jnp.zeros((2, 0, 2), jnp.float32), jnp.asarray(rgb))
    retrieved = np.array([1, 0])
    anchor = centroids[1]
    start_world = perturbed(TRUTH, 0.15, 3.0, np.random.default_rng(7))
    start_local = geometry.pose_in_frame_f64(start_world, anchor)
    query = localize.Query(jnp.asarray(image / 127.5 - 1.0, jnp.float32), jnp.asarray(K, jnp.float32))
    got = localize.flow_refined(config, start_local, query, db, retrieved)
    hi, lo = np.asarray(db.centroid_hi), np.asarray(db.centroid_lo)
    offset = (hi[0] - hi[1]) + (lo[0] - lo[1])  # float32, as the offsets between submaps are formed
    gathered = np.concatenate([local[1][valid[1]], local[0][valid[0]] + offset])
    stored = (np.concatenate([rgb[1][valid[1]], rgb[0][valid[0]]]).astype(np.float32) + 1.0) * 127.5  # f16 colours
    want = flow_refine.refine_pose(start_local, gathered, stored, image, K, rounds=2).pose
    np.testing.assert_allclose(got, want, atol=1e-6)
    error = flow_refine.pose_step(geometry.pose_in_frame_f64(got, -anchor), TRUTH)
    assert error[0] < 0.03 and error[1] < 0.5, error
    no_colours = db._replace(colours=jnp.zeros((2, 0, 3), jnp.float16))
    with pytest.raises(ValueError, match="model.point.colour_features"):
        localize.flow_refined(config, start_local, query, no_colours, retrieved)
