"""Learning probe: how well a trained model matches points to patches on held-out pairs.

Usage:
    python benchmarks/learning.py CONFIG --workdir DIR [--steps K] [--at S1,S2,...] [--recall]
        [--out benchmarks/results/learning.json] [--config.KEY=VALUE ...]

Trains CONFIG to K steps in DIR first when --steps is given (resuming what DIR holds; the same
seed and steps give the same batches, so variants compare at equal data), then, for each
checkpoint step in --at (default: the latest), builds the database of the test areas with that
checkpoint and scores every test query against the database submap covering most of its view,
labels as in training (`evaluate.pair_accuracies`): the visibility AUC of p(in image), the best
and top-5 patches of in-image points with their chance levels, and the patch accuracy against
the always-"not in image" answer. --recall also runs the full evaluation (retrieval, pixels,
PnP) of the latest checkpoint for the localization recall; --colour_baseline scores a no-learning
nearest-mean-colour patch on the same pairs. Prints a table, writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def probe(config, workdir: str, step: int | None) -> dict:
    """Held-out pair metrics of one checkpoint (see the module docstring)."""
    from ep2p_jax import database as database_lib
    from ep2p_jax import evaluate, train
    from ep2p_jax import localize as localize_lib
    from ep2p_jax.data import benchmark
    from ep2p_jax.models.ep2p import EP2PLoc

    _, test_areas = train.resolve_areas(config)
    params, step = localize_lib.restore_params(workdir, config, step)
    db = database_lib.concatenate([database_lib.build_database(config, params, area, checkpoint_step=step,
                                                               progress=False) for area in test_areas])
    root, split_dir = config.data.root, config.data.split_dir
    queries = [(area, entry) for area in test_areas for entry in benchmark.read_split(root, split_dir, area, "test")]
    image_hw = tuple(config.model.image_hw)
    Ks = np.stack([benchmark.load_image(entry.image_path, image_hw, entry.K)[1] for _, entry in queries])
    coverage = evaluate.view_coverage(db, np.stack([entry.pose_cw for _, entry in queries]), Ks, config)
    model = EP2PLoc(config.model)
    pairs = evaluate.pair_accuracies(config, params, db, queries, coverage, evaluate._label_fn(config, model.stride))
    chance = 100.0 / int(np.prod(model.patch_grid(image_hw)))
    return {"step": step, **pairs, "pair_patch_chance_in_image": chance}


def _baseline_pairs(config, workdir: str, step: int | None = None):
    """The held-out pairs of `probe`, for the no-learning baselines: yields per pair (points f[M, 3] in
    the submap's host-centred frame, in-image bool[M] (valid and label > 0), label i32[M], point
    colours f[M, 3] in [-1, 1] or None, query pixels f[H, W, 3], the database camera's T_cw in the
    same frame, its K)."""
    import jax

    from ep2p_jax import database as database_lib
    from ep2p_jax import evaluate, train
    from ep2p_jax import localize as localize_lib
    from ep2p_jax.data import batching, benchmark
    from ep2p_jax.models.ep2p import EP2PLoc

    _, test_areas = train.resolve_areas(config)
    if len(test_areas) != 1:
        raise ValueError("the no-learning baselines handle one test area")
    params, step = localize_lib.restore_params(workdir, config, step)
    db = database_lib.build_database(config, params, test_areas[0], checkpoint_step=step, progress=False)
    root, split_dir, image_hw = config.data.root, config.data.split_dir, tuple(config.model.image_hw)
    queries = benchmark.read_split(root, split_dir, test_areas[0], "test")
    Ks = np.stack([benchmark.load_image(entry.image_path, image_hw, entry.K)[1] for entry in queries])
    coverage = evaluate.view_coverage(db, np.stack([entry.pose_cw for entry in queries]), Ks, config)
    model = EP2PLoc(config.model)
    label_fn = evaluate._label_fn(config, model.stride)
    kept_index = jax.jit(lambda points, valid, pose, K: batching.visible_submap(
        points, valid, pose, K, image_hw=image_hw, budget=config.model.point_budget,
        kernel_size=database_lib.IPR_KERNEL_SIZE)[4])
    for index, entry in enumerate(queries):
        best = int(np.argmax(coverage[index]))
        if coverage[index, best] < config.data.positive_min_coverage:
            continue
        raw = benchmark.load_submap(db.pointcloud_paths[best])
        points, valid, centre = batching.fit_submap(raw, config.model.num_points, best)
        pose = evaluate._local_pose(db.pose_cw[best], centre)  # the submap's camera in its host-centred frame
        colours = benchmark.load_submap_colours(db.pointcloud_paths[best], len(raw))
        point_colours = None
        if colours is not None:
            fitted = batching.fit_colours(colours, len(raw), config.model.num_points, best)
            point_colours = fitted[np.asarray(kept_index(points, valid, pose.astype(np.float32), db.K[best]))]
        pixels, K = benchmark.load_image(entry.image_path, image_hw, entry.K)
        own, own_valid = batching.submap_in_frame(benchmark.load_submap(entry.pointcloud_path), config.model.num_points,
                                                  0, db.centroid[best])
        label, _ = jax.device_get(label_fn(db.points[best][None], db.valid[best][None],
                                           evaluate._local_pose(entry.pose_cw, db.centroid[best]).astype(np.float32),
                                           K.astype(np.float32), own, own_valid))
        yield (np.asarray(db.points[best]), db.valid[best] & (label[0] > 0), label[0], point_colours, pixels,
               evaluate._local_pose(db.pose_cw[best], db.centroid[best]), db.K[best])


def _score(ranked: np.ndarray, label: np.ndarray) -> tuple[int, int]:
    """(top-1 hits, top-5 hits) of ranked patch classes i32[N, >= 5] against labels i32[N]."""
    return int(np.sum(ranked[:, 0] == label)), int(np.sum((ranked[:, :5] == label[:, None]).any(1)))


def colour_baseline(config, workdir: str, step: int | None = None) -> dict:
    """No learning: each in-image point of the same held-out pairs goes to the patch whose mean colour
    is nearest to its own (chromaticity, L1; the map stores unlit material colours, the image lit
    ones). What local colour alone gives, next to the networks' top-1 / top-5."""
    from ep2p_jax.models.ep2p import EP2PLoc

    g, (h, w) = EP2PLoc(config.model).stride, tuple(config.model.image_hw)

    def chroma(rgb):  # rgb in [-1, 1]
        rgb = (rgb + 1.0) / 2.0
        return rgb / (rgb.sum(-1, keepdims=True) + 1e-3)

    top1 = top5 = counted = 0
    for _, inside, label, point_colours, pixels, _, _ in _baseline_pairs(config, workdir, step):
        if point_colours is None:
            raise ValueError("the colour baseline needs a coloured benchmark (format 2)")
        patch_mean = pixels[: h // g * g, : w // g * g].reshape(h // g, g, w // g, g, 3).mean((1, 3)).reshape(-1, 3)
        distance = np.abs(chroma(point_colours[inside])[:, None] - chroma(patch_mean)[None]).sum(-1)
        hits = _score(np.argsort(distance, axis=1, kind="stable")[:, :5] + 1, label[inside])
        top1, top5, counted = top1 + hits[0], top5 + hits[1], counted + int(inside.sum())
    return {"colour_baseline_top1_in_image": 100.0 * top1 / max(counted, 1),
            "colour_baseline_top5_in_image": 100.0 * top5 / max(counted, 1), "colour_baseline_points": counted}


def pose_prior_baseline(config, workdir: str, step: int | None = None) -> dict:
    """No learning: each in-image point of the same held-out pairs goes to the patch it projects to in
    the database image its submap was cut from (the patches ranked by distance from that projection),
    i.e. the database camera's pose taken for the query's. What the retrieved view's pose alone gives;
    points behind that camera rank patches from the image centre."""
    from ep2p_jax.models.ep2p import EP2PLoc

    g, (h, w) = EP2PLoc(config.model).stride, tuple(config.model.image_hw)
    rows, cols = np.meshgrid(np.arange(-(-h // g)), np.arange(-(-w // g)), indexing="ij")
    centres = np.stack([cols.reshape(-1) * g + (g - 1) / 2.0, rows.reshape(-1) * g + (g - 1) / 2.0], -1)
    top1 = top5 = counted = 0
    for points, inside, label, _, _, pose, K in _baseline_pairs(config, workdir, step):
        camera = points[inside].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
        depth = camera[:, 2]
        uv = (camera @ np.asarray(K, np.float64).T)[:, :2] / np.where(depth > 1e-6, depth, 1.0)[:, None]
        uv = np.where(depth[:, None] > 1e-6, uv, np.array([(w - 1) / 2.0, (h - 1) / 2.0]))
        distance = np.linalg.norm(uv[:, None] - centres[None], axis=-1)
        hits = _score(np.argsort(distance, axis=1, kind="stable")[:, :5] + 1, label[inside])
        top1, top5, counted = top1 + hits[0], top5 + hits[1], counted + int(inside.sum())
    return {"pose_prior_top1_in_image": 100.0 * top1 / max(counted, 1),
            "pose_prior_top5_in_image": 100.0 * top5 / max(counted, 1), "pose_prior_points": counted}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config")
    parser.add_argument("--workdir", required=True)
    parser.add_argument("--steps", type=int, default=None, help="train to this many steps first")
    parser.add_argument("--at", default="", help="checkpoint steps to probe, comma-separated (default: latest)")
    parser.add_argument("--recall", action="store_true", help="also run the full evaluation of the latest checkpoint")
    parser.add_argument("--colour_baseline", action="store_true",
                        help="also score the no-learning nearest-mean-colour patch on the same pairs")
    parser.add_argument("--pose_prior_baseline", action="store_true",
                        help="also score the no-learning projection with the database camera's pose on the same pairs")
    parser.add_argument("--out", default=None, help="JSON path (default: benchmarks/results/learning_<workdir name>.json)")
    args, overrides = parser.parse_known_args(sys.argv[1:] if argv is None else argv)

    from ep2p_jax import compile_cache
    from ep2p_jax import config as config_lib
    from ep2p_jax import train
    from ep2p_jax import localize as localize_lib

    compile_cache.enable_persistent_cache()
    if os.path.isfile(os.path.join(args.workdir, "config.json")) and args.steps is None:
        config = localize_lib.workdir_config(args.workdir)  # probe what was trained, as trained
    else:
        config = config_lib.apply_overrides(config_lib.load_config_file(args.config), overrides)
    start = time.perf_counter()
    if args.steps is not None:
        with config.unlocked():
            config.train.num_steps = args.steps
            config.eval.after_training = False
        train.train(config, args.workdir)
    train_s = time.perf_counter() - start
    config = localize_lib.workdir_config(args.workdir)
    steps = [int(s) for s in args.at.split(",") if s.strip()] or [None]
    rows = [probe(config, args.workdir, step) for step in steps]
    result = {"workdir": os.path.abspath(args.workdir), "train_s": train_s, "rows": rows,
              "config": json.loads(config_lib.to_json(config)), "machine": platform.machine(),
              "cpu_count": os.cpu_count(), "commit": _commit()}
    if args.colour_baseline:
        result.update(colour_baseline(config, args.workdir))
        print(f"no learning, nearest patch by mean colour: top-1 {result['colour_baseline_top1_in_image']:.2f} %, "
              f"top-5 {result['colour_baseline_top5_in_image']:.2f} % of {result['colour_baseline_points']} in-image points")
    if args.pose_prior_baseline:
        result.update(pose_prior_baseline(config, args.workdir))
        print(f"no learning, the database camera's projection: top-1 {result['pose_prior_top1_in_image']:.2f} %, "
              f"top-5 {result['pose_prior_top5_in_image']:.2f} % of {result['pose_prior_points']} in-image points")
    if args.recall:
        from ep2p_jax import evaluate

        results = evaluate.evaluate(config, args.workdir)
        result["recall"] = results["recall"]
        result["pixel_accuracy"] = results["pixel_accuracy"]
        result["global_recall_at_k"] = results["global_recall_at_k"]
    print(f"held-out pairs of {args.workdir} ({rows[0].get('pair_queries', 0)} queries, each with its best-covering "
          f"database submap)")
    header = ("step", "vis AUC", "top-1 in-img", "chance", "top-5 in-img", "chance", "patch acc", "always 0")
    print(" | ".join(f"{h:>12s}" for h in header))
    for row in rows:
        values = (row["step"], row.get("pair_visibility_auc", float("nan")), row.get("pair_patch_accuracy_in_image"),
                  row["pair_patch_chance_in_image"], row.get("pair_patch_top5_in_image"),
                  row.get("pair_patch_chance_top5"), row.get("pair_patch_accuracy"),
                  row.get("pair_patch_accuracy_always_not_in_image"))
        print(" | ".join(f"{v:12d}" if isinstance(v, int) else f"{float(v):12.3f}" for v in values))
    if "recall" in result:
        print("localization recall (0.1 m, 1 deg) / (0.25 m, 2 deg) / (1 m, 5 deg):",
              " / ".join(f"{result['recall'][k]:.1f} %" for k in ("0.1m_1deg", "0.25m_2deg", "1m_5deg")))
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _results import write_results

    name = os.path.basename(os.path.normpath(args.workdir))
    write_results(args.out or os.path.join(REPO, "benchmarks", "results", f"learning_{name}.json"), result)
    return 0


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


if __name__ == "__main__":
    sys.exit(main())
