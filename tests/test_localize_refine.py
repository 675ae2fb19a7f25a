"""eval.refine_rounds: localize.make_reclassify encodes the retrieved submaps again from a camera and
classifies them; for the anchor and for a second submap against an independent frame change."""

import jax
import jax.numpy as jnp
import numpy as np

from ep2p_jax import database, localize
from ep2p_jax.models import configs
from ep2p_jax.models.ep2p import EP2PLoc

K = np.array([[40.0, 0.0, 31.5], [0.0, 40.0, 31.5], [0.0, 0.0, 1.0]], np.float32)


def test_reclassify_encodes_every_retrieved_submap_from_the_camera_in_its_own_frame():
    config = configs.tiny()
    config.point.view_image = True
    config.point.view_prior = True
    config.point.colour_features = True
    model = EP2PLoc(config)
    params = model.init_params(jax.random.key(0))
    budget = config.point_budget
    rng = np.random.default_rng(0)
    points = rng.uniform(-3, 3, (2, budget, 3)).astype(np.float32)
    colours = rng.uniform(-1, 1, (2, budget, 3)).astype(np.float16)
    valid = rng.random((2, budget)) > 0.1
    offsets = np.array([[0.0, 0.0, 0.0], [0.7, -0.4, 0.2]], np.float32)  # submap 1's origin in submap 0's frame
    pose = np.eye(4, dtype=np.float32)
    pose[:3, :3] = np.array([[0.96, 0.0, 0.28], [0.0, 1.0, 0.0], [-0.28, 0.0, 0.96]], np.float32)
    pose[2, 3] = 4.0
    h, w = config.image_hw
    pixels = jnp.asarray(rng.uniform(-1, 1, (h, w, 3)), jnp.float32)
    dim = config.descriptor_dim
    db = database.DatabaseArrays(
        jnp.asarray(points), jnp.asarray(valid), jnp.zeros((2, budget, dim), jnp.float16),
        jnp.zeros((2, config.global_dim), jnp.float32), jnp.asarray(offsets), jnp.zeros((2, 3), jnp.float32),
        jnp.zeros((2, 0, 1), jnp.float16), jnp.zeros((2, 0, 2), jnp.float32), jnp.asarray(colours))
    reclassify = localize.make_reclassify(model)  # one compilation for both cameras
    got = np.asarray(reclassify(params, pixels, db, jnp.array([0, 1]), jnp.asarray(pose), jnp.asarray(K)))
    assert got.shape == (2, budget, 1 + int(np.prod(model.patch_grid((h, w)))))

    @jax.jit  # one compilation for both submaps (op by op took two minutes)
    def expected(points, valid, colours, camera):
        image = model.apply(params, pixels, method=EP2PLoc.encode_image)
        enc = model.apply(params, points, valid, colours, camera, K, method=EP2PLoc.encode_points)
        return jax.nn.log_softmax(model.apply(params, enc.point_desc, image.patch_desc, image.global_desc,
                                              method=EP2PLoc.classify_patches), -1)

    for index in range(2):
        camera = pose.copy()  # x_anchor = x + offset, so the camera in this submap's frame is T (x + offset)
        camera[:3, 3] += pose[:3, :3] @ offsets[index]
        want = expected(points[index], valid[index], colours[index].astype(np.float32), camera)
        np.testing.assert_allclose(got[index], np.asarray(want), rtol=1e-3, atol=2e-3)  # jit vs op by op
    # the camera matters (the model reads its submaps from it)
    moved = pose.copy()
    moved[0, 3] += 1.0
    other = np.asarray(reclassify(params, pixels, db, jnp.array([0, 1]), jnp.asarray(moved), jnp.asarray(K)))
    assert np.abs(other - got).max() > 2e-2


def test_refine_searches_keep_the_most_self_consistent_search_of_each_round(monkeypatch):
    """eval.refine_searches: every round runs that many pose searches with distinct seeds from the
    current estimate's classification; the one whose own reclassification scores highest replaces
    the estimate only when it beats the estimate's score. Searches and scores are stand-ins here, so
    the selection is checked exactly (the numeric parts have their own tests)."""
    import os

    from ep2p_jax import config as config_lib

    config = config_lib.load_config_file(os.path.join(os.path.dirname(__file__), "..", "experiments", "tiny.py"))
    with config.unlocked():
        config.eval.refine_rounds = 2
        config.eval.refine_searches = 3

    def pose_at(x):
        pose = np.eye(4)
        pose[0, 3] = x
        return pose

    # the score of a camera is read from its x translation; a round's candidates are found by seed
    scores = {0.0: 1.0, 1.0: 0.5, 2.0: 3.0, 3.0: 2.0, 4.0: 2.5, 5.0: 2.9, 6.0: 9.0}
    found_by_seed = {1: 1.0, 1 + localize.REFINE_SEED_STRIDE: 2.0, 1 + 2 * localize.REFINE_SEED_STRIDE: 3.0,
                     2: 4.0, 2 + localize.REFINE_SEED_STRIDE: 5.0, 2 + 2 * localize.REFINE_SEED_STRIDE: np.nan}
    seeds, priors = [], []

    def search(config, points, valid, log_prob, K, k, seed, prior_pose=None, prior_radius=None):
        seeds.append(seed)
        priors.append(None if prior_pose is None else float(prior_pose[0, 3]))
        x = 0.0 if prior_pose is None else found_by_seed[seed]
        return pose_at(x), 0.0, int(10 * x) if np.isfinite(x) else 0

    def self_score(config, pose, points, valid, log_prob, K):
        assert float(log_prob[0]) == float(pose[0, 3])  # scored under the classification from that pose
        return scores[float(pose[0, 3])]

    monkeypatch.setattr(localize, "_GATHER", lambda db, retrieved: (np.zeros((4, 3)), np.ones(4, bool), None))
    monkeypatch.setattr(localize, "_search", search)
    monkeypatch.setattr(localize, "_self_score", self_score)
    out = localize.LocalizeOutput(*([None] * len(localize.LocalizeOutput._fields)))._replace(
        retrieved=np.array([0]), class_log_prob=np.zeros((1, 4, 2)))
    pose, inliers = localize.likelihood_pose(config, out, None, np.eye(3), lambda p: np.array([p[0, 3]]))
    # round 1 from x=0 (score 1): candidates 1 (0.5), 2 (3.0), 3 (2.0) -> 2 kept;
    # round 2 from x=2 (score 3): 4 (2.5), 5 (2.9), a failed search -> none beats 3.0, x=2 stays
    assert float(pose[0, 3]) == 2.0 and inliers == 20
    assert seeds == [0] + sorted(found_by_seed, key=lambda s: (s % localize.REFINE_SEED_STRIDE, s))
    assert priors == [None, 0.0, 0.0, 0.0, 2.0, 2.0, 2.0]
    with config.unlocked():
        config.eval.refine_searches = 1  # one search per round: round 1 finds x=1 (0.5 < 1.0), round 2 x=4 (2.5)
    seeds.clear(), priors.clear()
    pose, _ = localize.likelihood_pose(config, out, None, np.eye(3), lambda p: np.array([p[0, 3]]))
    assert float(pose[0, 3]) == 4.0 and seeds == [0, 1, 2]
