"""Invisible 3D Point Removal (IPR, paper section 3.2): drop submap points hidden in the image.

D = per-pixel minimum depth of the projected points, O = maxpool_s(minpool_s(D)); a point is kept
iff it is the nearest at its pixel and the morphological opening does not remove it (z <= O).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ep2p_jax import geometry


def _sliding_window_reduce(values: jax.Array, kernel_size: int, axis: int, op, pad_value) -> jax.Array:
    """'same'-size, stride-1 window reduction of odd length along one axis, O(n log s).

    Windows of length 2L are built from two shifted windows of length L; the final window of
    length s combines two overlapping windows of the largest power of two L <= s (min and max
    are idempotent, so the overlap does not matter). For s = 9 that is 4 elementwise ops per
    pixel instead of the 8 of a direct reduction, and everything fuses into one XLA loop.
    """
    if kernel_size == 1:
        return values
    half = kernel_size // 2
    size = values.shape[axis]
    pad_width = [(0, 0)] * values.ndim
    pad_width[axis] = (half, half)
    padded = jnp.pad(values, pad_width, constant_values=pad_value)
    total = padded.shape[axis]

    def shifted(array, start, length):
        return jax.lax.slice_in_dim(array, start, start + length, axis=axis)

    window, length = padded, 1
    while 2 * length <= kernel_size:
        # window[i] covers [i, i + length); extend to [i, i + 2 length).
        valid_len = total - 2 * length + 1
        window = op(shifted(window, 0, valid_len), shifted(window, length, valid_len))
        length *= 2
    # Now window[i] covers [i, i + length); combine [i, i+L) and [i + s - L, i + s).
    return op(shifted(window, 0, size), shifted(window, kernel_size - length, size))


def min_pool(depth: jax.Array, kernel_size: int) -> jax.Array:
    """Separable 'same' min-pool of f[H, W] with +inf padding, O(HW log s)."""
    rows = _sliding_window_reduce(depth, kernel_size, 0, jnp.minimum, jnp.inf)
    return _sliding_window_reduce(rows, kernel_size, 1, jnp.minimum, jnp.inf)


def max_pool(depth: jax.Array, kernel_size: int) -> jax.Array:
    """Separable 'same' max-pool of f[H, W] with -inf padding, O(HW log s)."""
    rows = _sliding_window_reduce(depth, kernel_size, 0, jnp.maximum, -jnp.inf)
    return _sliding_window_reduce(rows, kernel_size, 1, jnp.maximum, -jnp.inf)


def pixel_indices(uv: jax.Array, z: jax.Array, image_hw: tuple[int, int]) -> tuple[jax.Array, jax.Array]:
    """Nearest pixel (round half to even) and whether it is in the image with z > 0.

    uv: f[M, 2], z: f[M] -> (flat index i32[M] (0 where outside), inside bool[M]).
    The bounds test is done on the rounded floats, so huge coordinates cannot overflow int32.
    """
    height, width = image_hw
    col = jnp.round(uv[:, 0])
    row = jnp.round(uv[:, 1])
    inside = (z > 0) & (col >= 0) & (col <= width - 1) & (row >= 0) & (row <= height - 1)
    flat = jnp.where(inside, row * width + col, 0).astype(jnp.int32)
    return flat, inside


def _check_inputs(points, pose, K, image_hw, kernel_size, valid) -> None:
    if not (isinstance(image_hw, tuple) and len(image_hw) == 2
            and all(isinstance(n, int) and n > 0 for n in image_hw)):
        raise ValueError(f"image_hw must be a static tuple of two positive ints (H, W), got {image_hw!r}")
    if not isinstance(kernel_size, int) or kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be a positive odd int ('same' pooling), got {kernel_size!r}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape [M, 3], got {points.shape}")
    if not jnp.issubdtype(points.dtype, jnp.floating):
        raise TypeError(f"points must be floating point, got dtype {points.dtype}")
    if pose.shape != (4, 4):
        raise ValueError(f"pose must have shape [4, 4] (world->camera), got {pose.shape}")
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape [3, 3], got {K.shape}")
    if valid is not None and (valid.shape != points.shape[:1] or valid.dtype != jnp.bool_):
        raise ValueError(f"valid must be bool[{points.shape[0]}], got {valid.dtype}{list(valid.shape)}")


def ipr_mask(
    points: jax.Array,
    pose: jax.Array,
    K: jax.Array,
    image_hw: tuple[int, int],
    kernel_size: int = 9,
    valid: jax.Array | None = None,
    depth_tolerance: float = 0.0,
) -> jax.Array:
    """Which points of a submap are visible in the image (paper eq. 2, kernel s = 9).

    Args:
      points: f[M, 3] world coordinates.
      pose: f[4, 4] world->camera T_cw.
      K: f[3, 3] intrinsics.
      image_hw: static (H, W).
      kernel_size: static odd pooling size s.
      valid: optional bool[M]; False marks padding that neither is kept nor occludes.
      depth_tolerance: static relative slack (ours; 0 = the paper): keep z <= O * (1 + tolerance),
        so points of the surface that wins a pixel are not hidden by a neighbour a few cm nearer
        (the ground-truth labels use it, `batching.patch_labels`).
    Returns:
      bool[M]: valid, z > 0, pixel inside the image, and z <= maxpool(minpool(D)) at its pixel.
    """
    points, pose, K = jnp.asarray(points), jnp.asarray(pose), jnp.asarray(K)
    valid = None if valid is None else jnp.asarray(valid)
    if isinstance(image_hw, list):
        image_hw = tuple(image_hw)
    _check_inputs(points, pose, K, image_hw, kernel_size, valid)
    if not isinstance(depth_tolerance, (int, float)) or not 0.0 <= depth_tolerance < 1.0:
        raise ValueError(f"depth_tolerance must be a static float in [0, 1), got {depth_tolerance!r}")
    if valid is None:
        valid = jnp.ones(points.shape[:1], dtype=bool)
    # The mask is piecewise constant in the inputs: no gradient flows, and none is asked of
    # the custom batching rule below.
    points, pose, K = (jax.lax.stop_gradient(a) for a in (points, pose, K))
    return _batched_kernel(image_hw, kernel_size, float(depth_tolerance))(points, pose, K, valid)


def _visible(points, pose, K, valid, image_hw, kernel_size, depth_tolerance=0.0):
    height, width = image_hw
    uv, z = geometry.project(points, pose, K)
    flat, inside = pixel_indices(uv, z, image_hw)
    inside = inside & valid
    # Outside points are scattered out of range and dropped, so they never occlude.
    scatter_index = jnp.where(inside, flat, height * width)
    depth = jnp.full((height * width,), jnp.inf, dtype=z.dtype)
    depth = depth.at[scatter_index].min(z, mode="drop").reshape(height, width)
    opened = max_pool(min_pool(depth, kernel_size), kernel_size).reshape(-1)
    if depth_tolerance:
        return inside & (z <= opened[flat] * (1.0 + depth_tolerance))
    return inside & (z <= opened[flat])


@functools.lru_cache(maxsize=None)
def _batched_kernel(image_hw: tuple[int, int], kernel_size: int, depth_tolerance: float = 0.0):
    """The jitted kernel for one (image size, kernel), batched by a loop over submaps.

    Measured on a 2-core CPU at 1080x1080: XLA's vmapped scatter + pooling costs ~6x one
    submap for a batch of 4, the loop ~4.2x (one image already fills the memory bandwidth).
    """

    @jax.custom_batching.custom_vmap
    def kernel(points, pose, K, valid):
        return _visible(points, pose, K, valid, image_hw, kernel_size, depth_tolerance)

    @kernel.def_vmap
    def _loop_over_batch(axis_size, in_batched, points, pose, K, valid):
        args = [a if batched else jnp.broadcast_to(a, (axis_size,) + a.shape)
                for a, batched in zip((points, pose, K, valid), in_batched)]
        return jax.lax.map(lambda a: kernel(*a), tuple(args)), True

    return jax.jit(kernel)


@functools.partial(jax.jit, static_argnames=("image_hw", "kernel_size"))
def ipr_mask_dense(points, pose, K, image_hw, kernel_size=9, valid=None):
    """The dense 2-D s x s pooling formulation (the official MaxPool2d way), for benchmarks.

    Same output as `ipr_mask`, O(HW s^2) pooling through `lax.reduce_window`; not validated.
    """
    height, width = image_hw
    uv, z = geometry.project(points, pose, K)
    flat, inside = pixel_indices(uv, z, image_hw)
    if valid is not None:
        inside = inside & valid
    depth = jnp.full((height * width,), jnp.inf, dtype=z.dtype)
    depth = depth.at[jnp.where(inside, flat, height * width)].min(z, mode="drop")
    depth = depth.reshape(height, width)
    window = (kernel_size, kernel_size)
    pad = [(kernel_size // 2, kernel_size // 2)] * 2
    eroded = jax.lax.reduce_window(depth, jnp.inf, jax.lax.min, window, (1, 1), pad)
    opened = jax.lax.reduce_window(eroded, -jnp.inf, jax.lax.max, window, (1, 1), pad)
    return inside & (z <= opened.reshape(-1)[flat])
