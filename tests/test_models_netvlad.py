"""NetVLAD: NumPy reference, permutation invariance, masked entries, unit norm."""

import jax
import numpy as np
import pytest

from ep2p_jax.models import netvlad, testing

N, D = 40, 16


@pytest.fixture(scope="module")
def vlad():
    module = netvlad.NetVLAD(num_clusters=5, out_dim=12)
    x = np.zeros((N, D), np.float32)
    params = testing.random_params(module, x, np.ones(N, bool), seed=0)
    return jax.jit(module.apply), params


def _reference(x, valid, p):
    x = x[valid] / np.linalg.norm(x[valid], axis=1, keepdims=True)
    logits = x @ p["assign"]["kernel"] + p["assign"]["bias"]
    a = np.exp(logits - logits.max(1, keepdims=True))
    a /= a.sum(1, keepdims=True)
    vlad = np.stack([(a[:, k:k + 1] * (x - p["centres"][k])).sum(0) for k in range(a.shape[1])])
    vlad /= np.linalg.norm(vlad, axis=1, keepdims=True)
    vlad = vlad.reshape(-1) / np.linalg.norm(vlad)
    out = vlad @ p["fc"]["kernel"] + p["fc"]["bias"]
    return out / np.linalg.norm(out)


def test_matches_numpy_reference(vlad):
    apply, params = vlad
    rng = np.random.default_rng(1)
    x = rng.normal(size=(N, D)).astype(np.float32)
    valid = rng.random(N) < 0.7
    out = np.asarray(apply(params, x, valid))
    assert out.shape == (12,)
    np.testing.assert_allclose(np.linalg.norm(out), 1.0, rtol=1e-5)
    ref = _reference(x.astype(np.float64), valid, jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"]))
    np.testing.assert_allclose(out, ref, atol=1e-5)


def test_permutation_and_mask_invariance(vlad):
    apply, params = vlad
    rng = np.random.default_rng(2)
    x = rng.normal(size=(N, D)).astype(np.float32)
    valid = np.arange(N) < 30
    base = np.asarray(apply(params, x, valid))
    perm = rng.permutation(N)
    np.testing.assert_allclose(np.asarray(apply(params, x[perm], valid[perm])), base, atol=1e-6)
    junk = x.copy()
    junk[30:] = 1e3 * rng.normal(size=(N - 30, D))
    np.testing.assert_allclose(np.asarray(apply(params, junk, valid)), base, atol=1e-6)
    # a valid entry does matter
    assert np.abs(np.asarray(apply(params, junk, np.arange(N) < 29)) - base).max() > 1e-4


def test_init_scales():
    """assign_scale: assignment logits of unit inputs with std assign_scale; centre_scale 0: zero centres."""
    module = netvlad.NetVLAD(num_clusters=64, out_dim=12, assign_scale=100.0, centre_scale=0.0)
    params = module.init(jax.random.PRNGKey(0), np.zeros((N, 128), np.float32), np.ones(N, bool))["params"]
    kernel = np.asarray(params["assign"]["kernel"])
    np.testing.assert_allclose(kernel.std() * np.sqrt(128), 100.0, rtol=0.05)
    assert not np.any(np.asarray(params["centres"]))
