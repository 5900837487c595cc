"""The service's default estimator, mirrored exactly from `src/core/solver.rs` (`consensus`).

The network's translation generalises poorly on the generated validation pairs while its logits
still rank inliers well above their base rate, so serving estimates R and t by
hypothesise-and-verify over the highest-scored correspondences instead of trusting `t'`.
Evaluation must score what serving answers, and the golden file pins the two implementations to
each other, so this is a line-for-line twin: the same pool, the same SplitMix64 sequence, the
same degeneracy tests, f64 throughout.
"""

from __future__ import annotations

import numpy as np

POOL = 256
HYPOTHESES = 500
POLISH_ROUNDS = 3
SEED = 0x9E3779B97F4A7C15
MIN_INLIERS = 3
RANK_TOLERANCE = 1e-6
_MASK = (1 << 64) - 1


class SplitMix64:
    def __init__(self, seed: int):
        self.state = seed

    def next(self) -> int:
        self.state = (self.state + 0x9E3779B97F4A7C15) & _MASK
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
        return z ^ (z >> 31)

    def below(self, n: int) -> int:
        return self.next() % n


def _has_rank_two(singular: np.ndarray) -> bool:
    s = np.sort(singular)[::-1]
    return bool(np.isfinite(s).all() and s[0] > 0 and s[1] > RANK_TOLERANCE * s[0])


def fit(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Kabsch with equal weights; None where the Rust solver reports degenerate geometry."""
    mx, my = x.mean(0), y.mean(0)
    dx, dy = x - mx, y - my
    if not _has_rank_two(np.linalg.svd(dx.T @ dx, compute_uv=False)):
        return None
    h = dy.T @ dx
    u, s, vt = np.linalg.svd(h)
    if not _has_rank_two(s):
        return None
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    r = u @ d @ vt
    return r, my - r @ mx


def _split(correspondences: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return correspondences[:, :3].astype(np.float64), correspondences[:, 3:].astype(np.float64)


def _within(x: np.ndarray, y: np.ndarray, r: np.ndarray, t: np.ndarray, threshold: float) -> np.ndarray:
    return np.linalg.norm(x @ r.T + t - y, axis=1) < threshold


def inliers(correspondences: np.ndarray, r: np.ndarray, t: np.ndarray, threshold: float) -> np.ndarray:
    """Indices of the correspondences within `threshold` of `y = R x + t`, as the service labels them."""
    return np.flatnonzero(_within(*_split(correspondences), r, t, threshold))


def consensus(correspondences: np.ndarray, logits: np.ndarray, threshold: float):
    """correspondences [N, 6] (caller's frame), logits [N] -> (R [3, 3], t [3]) or None."""
    x, y = _split(correspondences)
    order = np.lexsort((np.arange(len(logits)), -logits.astype(np.float64)))
    pool = order[: min(POOL, len(order))]
    rng = SplitMix64(SEED)
    best, most = None, -1
    for _ in range(HYPOTHESES):
        a = pool[rng.below(len(pool))]
        b = pool[rng.below(len(pool))]
        while b == a:
            b = pool[rng.below(len(pool))]
        c = pool[rng.below(len(pool))]
        while c in (a, b):
            c = pool[rng.below(len(pool))]
        idx = [a, b, c]
        fitted = fit(x[idx], y[idx])
        if fitted is None:
            continue
        r, t = fitted
        support = int(_within(x, y, r, t, threshold).sum())
        if support > most:
            best, most = fitted, support
    if best is None:
        return None
    r, t = best
    for _ in range(POLISH_ROUNDS):
        inside = _within(x, y, r, t, threshold)
        if inside.sum() < MIN_INLIERS:
            break
        fitted = fit(x[inside], y[inside])
        if fitted is None:
            break
        r, t = fitted
    return r, t


def consensus_or(
    correspondences: np.ndarray, logits: np.ndarray, threshold: float, r: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The consensus answer, or (r, t) (the network estimator's) where no triple of the pool is a
    proper triangle: the service then answers `valid: false`, and evaluation scores the other."""
    found = consensus(correspondences, logits, threshold)
    return found if found is not None else (r, t)
