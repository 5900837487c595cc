"""Free space: how much of one scan an answer puts where the other scan's sensor saw through. The
twin of `src/core/clouds/free_space.rs`, whose module docs say what it measures and why.

Each scan's voxels, seen from its sensor (`viewpoint`, in the scan's own frame), fill a range
image of BIN_DEG bins of azimuth and elevation about its own pole (the frame's axis along which
their directions spread least, `_pole`): the nearest range in each bin, a voxel filling
every bin its cube covers (at most SPLAT_BINS either side of its centre's). A voxel of the other
scan, moved by the answer, contradicts it where its own bin holds a voxel and it lies more than
`margin` nearer the sensor than the nearest voxel of that bin and of its eight neighbours.
"""

from __future__ import annotations

import numpy as np

BIN_DEG = 0.5
AZIMUTH_BINS = 720  # 360 / BIN_DEG: azimuth wraps round
SPLAT_BINS = 4
# Names this measure in the caches of answers measured with it (`training.verifier`): a change
# to what it measures changes the name, and cached answers are measured again.
MEASURE = f"splat {SPLAT_BINS}, poles of least spread"


def _offsets(points: np.ndarray, viewpoint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each point's offset from the viewpoint and its range, for the points not at it."""
    d = points - viewpoint
    r = np.linalg.norm(d, axis=1)
    keep = np.isfinite(r) & (r > 0)
    return d[keep], r[keep]


def _pole(d: np.ndarray, r: np.ndarray) -> int:
    """The axis along which the directions spread least: the least sum of squares of that
    component of the unit directions (the first of equals)."""
    u = d / r[:, None]
    return int(np.argmin((u * u).sum(0)))


def _angles(d: np.ndarray, r: np.ndarray, pole: int) -> tuple[np.ndarray, np.ndarray]:
    """(azimuth, elevation) about `pole`, radians: azimuth turns from the next axis along."""
    first, second = d[:, (pole + 1) % 3], d[:, (pole + 2) % 3]
    return np.arctan2(second, first), np.arcsin(np.clip(d[:, pole] / r, -1.0, 1.0))


def _bin(angle: np.ndarray) -> np.ndarray:
    """The bin of each angle, unwrapped."""
    return np.floor(angle / np.radians(BIN_DEG)).astype(np.int64)


def _covered(angle: np.ndarray, half_width: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The centre's bin and the first and last bins a voxel covers along one angle."""
    own = _bin(angle)
    return (
        own,
        np.maximum(_bin(angle - half_width), own - SPLAT_BINS),
        np.minimum(_bin(angle + half_width), own + SPLAT_BINS),
    )


class RangeImage:
    """The nearest range of a scan's voxels (of side `voxel`; 0: points, each filling only its own
    bin) in each bin, seen from its viewpoint: every azimuth over the rows of elevation they
    cover and one row more each side."""

    def __init__(self, points: np.ndarray, viewpoint: np.ndarray, voxel: float):
        self.viewpoint = np.asarray(viewpoint, dtype=np.float64)
        d, r = _offsets(np.asarray(points, dtype=np.float64), self.viewpoint)
        self.pole = _pole(d, r)
        azimuth, elevation = _angles(d, r, self.pole)
        half_width = np.arctan(0.5 * voxel / r)
        a, a_first, a_last = _covered(azimuth, half_width)
        e, e_first, e_last = _covered(elevation, half_width)
        self.lowest = int(e_first.min()) - 1 if len(r) else 0
        rows = int(e_last.max()) - self.lowest + 2 if len(r) else 0
        self.nearest = np.full((rows, AZIMUTH_BINS), np.inf)
        for da in range(-SPLAT_BINS, SPLAT_BINS + 1):
            for de in range(-SPLAT_BINS, SPLAT_BINS + 1):
                m = (a + da >= a_first) & (a + da <= a_last) & (e + de >= e_first) & (e + de <= e_last)
                at = (e[m] + de - self.lowest, (a[m] + da) % AZIMUTH_BINS)
                np.minimum.at(self.nearest, at, r[m])

    def contradicted(self, points: np.ndarray, margin: float) -> float:
        """The share of `points` (in this image's frame) whose own bin holds a voxel that lie more
        than `margin` nearer than every voxel of that bin and its neighbours; 0 where none does."""
        d, r = _offsets(np.asarray(points, dtype=np.float64), self.viewpoint)
        azimuth, elevation = _angles(d, r, self.pole)
        a, row = _bin(azimuth) % AZIMUTH_BINS, _bin(elevation) - self.lowest
        inside = (row >= 0) & (row < len(self.nearest))
        a, row, r = a[inside], row[inside], r[inside]
        seen = np.isfinite(self.nearest[row, a])
        # A bin that holds a voxel is never in the first or last row: its neighbours are inside.
        a, row, r = a[seen], row[seen], r[seen]
        nearest = np.full(len(r), np.inf)
        for da in (-1, 0, 1):
            for de in (-1, 0, 1):
                nearest = np.minimum(nearest, self.nearest[row + de, (a + da) % AZIMUTH_BINS])
        return float((r < nearest - margin).sum() / len(r)) if len(r) else 0.0


class Scene:
    """Two scans' voxels (of side `voxel`) and range images: what an answer for them is checked
    against."""

    def __init__(
        self,
        source: np.ndarray,
        target: np.ndarray,
        voxel: float,
        source_viewpoint=(0, 0, 0),
        target_viewpoint=(0, 0, 0),
    ):
        self.source, self.target = np.asarray(source, np.float64), np.asarray(target, np.float64)
        self.source_image = RangeImage(self.source, source_viewpoint, voxel)
        self.target_image = RangeImage(self.target, target_viewpoint, voxel)

    def contradicted(self, rotation: np.ndarray, translation: np.ndarray, margin: float) -> float:
        """The larger of the two shares under `y = R x + t`: the source's voxels moved into the
        target's frame against the target's image, and the target's moved back against the
        source's."""
        forward = self.target_image.contradicted(self.source @ rotation.T + translation, margin)
        backward = self.source_image.contradicted((self.target - translation) @ rotation, margin)
        return max(forward, backward)
