"""Free space: how much of one scan an answer puts where the other scan's sensor saw through. The
twin of `src/core/clouds/free_space.rs`, whose module docs say what it measures and why.

Each scan's voxels, seen from its sensor (`viewpoint`, in the scan's own frame), fill a range
image of BIN_DEG bins of azimuth and elevation: the nearest range in each bin. A voxel of the other
scan, moved by the answer, contradicts it where its own bin holds a voxel and it lies more than
`margin` nearer the sensor than the nearest voxel of that bin and of its eight neighbours.
"""

from __future__ import annotations

import numpy as np

BIN_DEG = 0.5
AZIMUTH_BINS = 720  # 360 / BIN_DEG: azimuth wraps round


def _bins(points: np.ndarray, viewpoint: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(azimuth bin, elevation bin, range) of each point not at the viewpoint."""
    d = points - viewpoint
    r = np.linalg.norm(d, axis=1)
    d, r = d[r > 0], r[r > 0]
    bin_rad = np.radians(BIN_DEG)
    azimuth = np.floor(np.arctan2(d[:, 1], d[:, 0]) / bin_rad).astype(np.int64) % AZIMUTH_BINS
    elevation = np.floor(np.arcsin(np.clip(d[:, 2] / r, -1.0, 1.0)) / bin_rad).astype(np.int64)
    return azimuth, elevation, r


def _key(azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    return elevation * AZIMUTH_BINS + azimuth


class RangeImage:
    """The nearest range of a scan's voxels in each bin, seen from its viewpoint."""

    def __init__(self, points: np.ndarray, viewpoint: np.ndarray):
        self.viewpoint = np.asarray(viewpoint, dtype=np.float64)
        azimuth, elevation, r = _bins(np.asarray(points, dtype=np.float64), self.viewpoint)
        keys = _key(azimuth, elevation)
        order = np.argsort(keys, kind="stable")
        keys, r = keys[order], r[order]
        self.keys, start = np.unique(keys, return_index=True)
        self.nearest = np.minimum.reduceat(r, start) if len(r) else np.zeros(0)

    def _lookup(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not len(self.keys):
            return np.zeros(len(keys), dtype=bool), np.zeros(len(keys))
        i = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        found = self.keys[i] == keys
        return found, np.where(found, self.nearest[i], np.inf)

    def contradicted(self, points: np.ndarray, margin: float) -> float:
        """The share of `points` (in this image's frame) whose own bin holds a voxel that lie more
        than `margin` nearer than every voxel of that bin and its neighbours; 0 where none does."""
        azimuth, elevation, r = _bins(np.asarray(points, dtype=np.float64), self.viewpoint)
        seen, nearest = self._lookup(_key(azimuth, elevation))
        for da in (-1, 0, 1):
            for de in (-1, 0, 1):
                _, there = self._lookup(_key((azimuth + da) % AZIMUTH_BINS, elevation + de))
                nearest = np.minimum(nearest, there)
        n_seen = int(seen.sum())
        return float((seen & (r < nearest - margin)).sum() / n_seen) if n_seen else 0.0


class Scene:
    """Two scans' voxels and range images: what an answer for them is checked against."""

    def __init__(
        self, source: np.ndarray, target: np.ndarray, source_viewpoint=(0, 0, 0), target_viewpoint=(0, 0, 0)
    ):
        self.source, self.target = np.asarray(source, np.float64), np.asarray(target, np.float64)
        self.source_image = RangeImage(self.source, source_viewpoint)
        self.target_image = RangeImage(self.target, target_viewpoint)

    def contradicted(self, rotation: np.ndarray, translation: np.ndarray, margin: float) -> float:
        """The larger of the two shares under `y = R x + t`: the source's voxels moved into the
        target's frame against the target's image, and the target's moved back against the
        source's."""
        forward = self.target_image.contradicted(self.source @ rotation.T + translation, margin)
        backward = self.source_image.contradicted((self.target - translation) @ rotation, margin)
        return max(forward, backward)
