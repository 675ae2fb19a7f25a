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
