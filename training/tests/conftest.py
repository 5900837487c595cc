"""Shared fixtures: a tiny synthetic shard set (no Open3D needed) in a temporary cache."""

from __future__ import annotations

import numpy as np
import pytest

from training.constructed import synthetic_pair


def write_synthetic_set(root, name: str, pairs: int, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    made = [
        synthetic_pair(n, int(s), inlier_ratio=rng.uniform(0.1, 0.5))
        for s in rng.integers(1 << 30, size=pairs)
    ]
    corr, r, t, labels = (np.stack(a) for a in zip(*made, strict=True))
    folder = root / "data" / name
    folder.mkdir(parents=True)
    np.savez(
        folder / "shard-00000.npz",
        correspondences=corr,
        labels=labels,
        rotation=r.astype(np.float32),
        translation=t.astype(np.float32),
        inlier_ratio=labels.mean(1).astype(np.float32),
        overlap=np.ones(pairs, np.float32),
        kind=np.zeros(pairs, np.uint8),
    )


@pytest.fixture
def synthetic_cache(tmp_path, monkeypatch):
    """$DETARNET_CACHE with sets `train` (64 pairs) and `val` (16 pairs) of 256 correspondences."""
    write_synthetic_set(tmp_path, "train", 64, 256, seed=1)
    write_synthetic_set(tmp_path, "val", 16, 256, seed=2)
    monkeypatch.setenv("DETARNET_CACHE", str(tmp_path))
    return tmp_path
