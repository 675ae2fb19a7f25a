"""Shared by the benchmark scripts: write the result JSON atomically and say where."""

import json

from ep2p_jax.atomic_io import atomic_write_text


def write_results(path: str, result: dict) -> None:
    atomic_write_text(path, json.dumps(result, indent=2))
    print(f"wrote {path}")
