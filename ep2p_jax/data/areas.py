"""Which areas of a benchmark train and which test: the config's lists, or the roles in
<root>/benchmark.json; and the embedded default's generation when its benchmark is missing."""

from __future__ import annotations

import copy
import json
import os

import ml_collections


def resolve_areas(config: ml_collections.ConfigDict) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(train_areas, test_areas) from the config, or from <root>/benchmark.json when empty."""
    train, test = tuple(config.data.train_areas), tuple(config.data.test_areas)
    if train and test:
        return train, test
    meta_path = os.path.join(config.data.root, "benchmark.json")
    if not os.path.isfile(meta_path):
        raise FileNotFoundError(f"data.train_areas/test_areas are empty and {meta_path} does not exist")
    with open(meta_path, encoding="utf-8") as handle:
        meta = json.load(handle)
    # data_prep.synthetic writes "areas": [{"name": ..., "role": "train" | "test"}, ...]
    areas = meta.get("areas", [])
    if not isinstance(areas, list) or not all(isinstance(a, dict) and "name" in a for a in areas):
        raise ValueError(f"{meta_path}: 'areas' must be a list of {{'name', 'role'}} objects")
    meta_train = tuple(a["name"] for a in areas if a.get("role") == "train")
    meta_test = tuple(a["name"] for a in areas if a.get("role") == "test")
    return train or meta_train, test or meta_test


def with_resolved_areas(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """A copy of config with data.train_areas / test_areas as `resolve_areas` gives them (the
    caller's config is left as it was: commands never mutate the config they are given)."""
    train_areas, test_areas = resolve_areas(config)
    resolved = copy.deepcopy(config)
    with resolved.unlocked():
        resolved.data.train_areas, resolved.data.test_areas = train_areas, test_areas
    return resolved


def ensure_benchmark(config: ml_collections.ConfigDict) -> None:
    """The embedded default generates its synthetic benchmark when it is missing; real-data
    configs fail with the preparation command to run."""
    root, split_dir = config.data.root, config.data.split_dir
    if config.data.synthetic_preset and os.path.isfile(os.path.join(root, "benchmark.json")):
        return  # complete (written last by the generator)
    if not config.data.synthetic_preset and os.path.isdir(os.path.join(root, split_dir)):
        return
    if not config.data.synthetic_preset:
        hint = f"; prepare it with: {config.data.prepare_command}" if config.data.prepare_command else ""
        raise FileNotFoundError(f"benchmark not found: {os.path.join(root, split_dir)} does not exist{hint}")
    from data_prep import synthetic  # only the embedded default reaches back to generation

    # a folder an interrupted generation left is resumed (data_prep.synthetic: finished areas kept)
    print(f"generating the synthetic benchmark (preset {config.data.synthetic_preset}) in {root}", flush=True)
    synthetic.generate(root, config.data.synthetic_preset, config.seed, None, False)
