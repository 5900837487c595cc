"""The shard cache (the ARCHITECTURE.md shard contract): writing, checking, reading and loading
sets of shards.

Shards are plain npz files so that generation, conversion of real data (`converters.py`),
training, evaluation and the benchmarks share one format, and nothing here needs torch.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from . import features as F

FIELDS = {
    "correspondences": np.float32,
    "labels": np.uint8,
    "rotation": np.float32,
    "translation": np.float32,
    "inlier_ratio": np.float32,
    "overlap": np.float32,
    "kind": np.uint8,
}


def cache_dir() -> Path:
    return Path(os.environ.get("DETARNET_CACHE", Path.home() / ".cache" / "detarnet"))


def set_dir(name: str, root: Path | str | None = None) -> Path:
    """`$DETARNET_CACHE/data/<name>` (or `<root>/<name>`)."""
    return (Path(root) if root is not None else cache_dir() / "data") / name


def shard_path(directory: Path | str, index: int) -> Path:
    return Path(directory) / f"shard-{index:05d}.npz"


def stack_pairs(pairs: list[F.Pair]) -> dict[str, np.ndarray]:
    """List of Pair -> the shard contract's arrays."""
    return {
        "correspondences": np.stack([p.correspondences for p in pairs]).astype(np.float32),
        "labels": np.stack([p.labels for p in pairs]).astype(np.uint8),
        "rotation": np.stack([p.rotation for p in pairs]).astype(np.float32),
        "translation": np.stack([p.translation for p in pairs]).astype(np.float32),
        "inlier_ratio": np.array([p.inlier_ratio for p in pairs], np.float32),
        "overlap": np.array([p.overlap for p in pairs], np.float32),
        "kind": np.array([p.kind for p in pairs], np.uint8),
    }


def write_shard(path: Path | str, arrays: dict[str, np.ndarray]) -> Path:
    """Atomic write (temporary file + rename), so a killed run never leaves half a shard."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    check_shard(arrays)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **{k: np.ascontiguousarray(arrays[k], FIELDS[k]) for k in FIELDS})
    os.replace(tmp, path)
    return path


def check_shard(a: dict[str, np.ndarray]) -> None:
    """Raise if arrays do not follow the shard contract."""
    p, n = a["correspondences"].shape[:2]
    want = {
        "correspondences": (p, n, 6),
        "labels": (p, n),
        "rotation": (p, 3, 3),
        "translation": (p, 3),
        "inlier_ratio": (p,),
        "overlap": (p,),
        "kind": (p,),
    }
    for k, shape in want.items():
        if k not in a:
            raise ValueError(f"shard lacks {k}")
        if tuple(a[k].shape) != shape:
            raise ValueError(f"{k} has shape {a[k].shape}, want {shape}")


def read_shard(path: Path | str) -> dict[str, np.ndarray]:
    """All arrays of one shard (numpy, contract dtypes)."""
    with np.load(path) as z:
        return {k: z[k] for k in FIELDS}


def list_shards(directory: Path | str) -> list[Path]:
    return sorted(Path(directory).glob("shard-*.npz"))


class ShardDataset:
    """Framework-light view over a set's shards: len(), [i] -> dict of one pair, iteration.

    Shards are opened lazily and a few are kept in memory (`cache_shards`), so random access
    over a whole set stays cheap; for epoch-style reading prefer `iter_shuffled`, which
    shuffles pairs within a window of shards (pairs of one shard come from one room)."""

    def __init__(self, directory: Path | str, cache_shards: int = 4) -> None:
        self.paths = list_shards(directory)
        if not self.paths:
            raise FileNotFoundError(f"no shards in {directory}")
        self.sizes = []
        for p in self.paths:
            with np.load(p) as z:
                self.sizes.append(int(z["kind"].shape[0]))
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)])
        self._cache: dict[int, dict[str, np.ndarray]] = {}
        self._order: list[int] = []
        self.cache_shards = cache_shards

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def shard(self, s: int) -> dict[str, np.ndarray]:
        if s not in self._cache:
            if len(self._order) >= self.cache_shards:
                self._cache.pop(self._order.pop(0))
            self._cache[s] = read_shard(self.paths[s])
            self._order.append(s)
        return self._cache[s]

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        if i < 0:
            i += len(self)
        s = int(np.searchsorted(self.offsets, i, side="right") - 1)
        a = self.shard(s)
        j = i - int(self.offsets[s])
        return {k: v[j] for k, v in a.items()}

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        for i in range(len(self)):
            yield self[i]

    def iter_shuffled(self, seed: int = 0, window: int = 4) -> Iterator[dict[str, np.ndarray]]:
        rng = np.random.default_rng(seed)
        order = rng.permutation(len(self.paths))
        for w in range(0, len(order), window):
            arrays = [read_shard(self.paths[s]) for s in order[w : w + window]]
            merged = {k: np.concatenate([a[k] for a in arrays]) for k in FIELDS}
            for j in rng.permutation(len(merged["kind"])):
                yield {k: v[j] for k, v in merged.items()}

    def arrays(self, key: str) -> np.ndarray:
        """One field over the whole set, e.g. arrays('inlier_ratio')."""
        out = []
        for p in self.paths:
            with np.load(p) as z:
                out.append(z[key])
        return np.concatenate(out)


def load_sets(names: list[str], limit: int | None = None) -> dict[str, np.ndarray]:
    """The sets' shards concatenated (the first `limit` pairs when given)."""
    keys = ("correspondences", "labels", "rotation", "translation", "kind")
    parts = {k: [] for k in keys}
    count = 0
    for name in names:
        for shard in list_shards(set_dir(name)):
            arrays = read_shard(shard)
            for k in keys:
                parts[k].append(arrays[k])
            count += len(arrays["labels"])
            if limit and count >= limit:
                break
    if not parts["labels"]:
        raise FileNotFoundError(f"no shards for {names} under {set_dir('')}")
    out = {k: np.concatenate(v) for k, v in parts.items()}
    return {k: v[:limit] for k, v in out.items()} if limit else out
