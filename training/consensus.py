"""The service's default estimator in numpy: a pinned behavioural twin of `consensus` in
`src/core/solver/` (`consensus.rs`), whose module docs (`mod.rs`) are the one description of
the algorithm.

Evaluation must score what serving answers, so this mirrors the Rust line for line: the same
candidates, the same tie-breaks (by rank), the same degeneracy tests, f64 throughout but for the
float32 compatibility test. The golden files (`tests/golden/consensus.json` and each model's)
are written from it by the export and checked against the Rust answer bit for bit, which is what
keeps the two the same. How each constant was chosen is measured in training/README.md
("Choices the paper leaves open").
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

CANDIDATES = 1024  # half the best-scored, half an even spread over the rest
SEEDS = 256
NEIGHBOURS = 20
# Polishing re-fits to the residual inliers at these fractions of the threshold.
POLISH_RADII = (1.0, 1.0, 0.8, 0.6, 0.5, 0.5)
MIN_INLIERS = 3
# The best-scoring hypotheses at least 2 degrees or half the threshold apart are re-ranked...
RERANKED = 10
DISTINCT_TRACE = 1 + 2 * np.cos(np.radians(2.0))  # trace(R_a^T R_b) below this: > 2 degrees apart
# ...by MSAC times their overlap at this fraction of the threshold.
OVERLAP_RADIUS = 0.3
# The network's estimate, polished like a pick, is the answer without any search where its MSAC
# support is at least this share of the correspondences and the scans coincide under it at
# least this much (the mean of the overlap's two shares).
SKIP_SUPPORT = 0.15
SKIP_OVERLAP = 0.4
RANK_TOLERANCE = 1e-6
# A hypothesis is a rival of the answer (`evidence`) when it is a grossly different motion:
# it turns the scene over this many degrees more, or moves the source centroid this many
# thresholds further (nearer ones are the answer's own basin, fitted less well).
RIVAL_DEGREES = 10.0
RIVAL_THRESHOLDS = 3.0
# The inliers' surface directions (`observability`): each of at most this many inliers, evenly
# strided, takes the plane of its this many nearest source points (itself included).
OBSERVED_INLIERS = 256
SURFACE_NEIGHBOURS = 10


class Rival(NamedTuple):
    """The best-scored hypothesis that is a distinct motion from the answer: its MSAC support
    over the answer's, and how far it is (degrees; metres at the source centroid)."""

    support: float
    degrees: float
    metres: float


class Found(NamedTuple):
    """The consensus's answer, the hypothesis it came from, whether the search ran, its rival."""

    rotation: np.ndarray
    translation: np.ndarray
    source: str
    searched: bool
    rival: Rival | None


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


def _squared_residuals(x: np.ndarray, y: np.ndarray, r: np.ndarray, t: np.ndarray) -> np.ndarray:
    return ((x @ r.T + t - y) ** 2).sum(1)


def inliers(correspondences: np.ndarray, r: np.ndarray, t: np.ndarray, threshold: float) -> np.ndarray:
    """Indices of the correspondences within `threshold` of `y = R x + t`, as the service labels them."""
    x, y = _split(correspondences)
    return np.flatnonzero(np.linalg.norm(x @ r.T + t - y, axis=1) < threshold)


def _polish(x: np.ndarray, y: np.ndarray, r: np.ndarray, t: np.ndarray, threshold: float):
    for radius in POLISH_RADII:
        inside = _squared_residuals(x, y, r, t) < (radius * threshold) ** 2
        if inside.sum() < MIN_INLIERS:
            break
        fitted = fit(x[inside], y[inside])
        if fitted is None:
            break
        r, t = fitted
    return r, t


def msac(x: np.ndarray, y: np.ndarray, r: np.ndarray, t: np.ndarray, threshold: float) -> float:
    return float(np.maximum(0.0, 1.0 - _squared_residuals(x, y, r, t) / threshold**2).sum())


def _distinct(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], threshold: float) -> bool:
    return (
        float(np.sum(a[0] * b[0])) < DISTINCT_TRACE
        or float(np.sum((a[1] - b[1]) ** 2)) > (0.5 * threshold) ** 2
    )


def _distinct_points(points: np.ndarray) -> np.ndarray:
    return np.unique(points + 0.0, axis=0)  # + 0.0: -0.0 and 0.0 are one point


class Overlap:
    """How well the two point sets coincide under a motion (see the module docs), in [0, 2]."""

    def __init__(self, x: np.ndarray, y: np.ndarray, radius: float):
        self.source, self.target = _distinct_points(x), _distinct_points(y)
        self.source_tree, self.target_tree = cKDTree(self.source), cKDTree(self.target)
        self.radius = radius

    def _share_within(self, points: np.ndarray, tree: cKDTree, of: np.ndarray) -> float:
        _, nearest = tree.query(points, distance_upper_bound=2 * self.radius)
        found = nearest < len(of)
        d = points[found] - of[nearest[found]]
        return float(((d * d).sum(1) < self.radius**2).sum() / len(points))

    def forward(self, r: np.ndarray, t: np.ndarray) -> float:
        """The share of source points that land near a target point under y = R x + t."""
        return self._share_within(self.source @ r.T + t, self.target_tree, self.target)

    def backward(self, r: np.ndarray, t: np.ndarray) -> float:
        """The same share the other way round."""
        return self._share_within((self.target - t) @ r, self.source_tree, self.source)

    def __call__(self, r: np.ndarray, t: np.ndarray) -> float:
        return self.forward(r, t) + self.backward(r, t)


def _squared_distances(points: np.ndarray) -> np.ndarray:
    """[M, M] squared distances, summed per coordinate in x, y, z order as the Rust twin's."""
    total = None
    for k in range(3):
        d = points[:, k, None] - points[None, :, k]
        d *= d
        total = d if total is None else np.add(total, d, out=total)
    return total


def compatibility(x: np.ndarray, y: np.ndarray, threshold: float) -> np.ndarray:
    """[M, M] bool: pairs whose distance is kept within `threshold` (never a point with itself).

    `| |x_a - x_b| - |y_a - y_b| | < threshold` without square roots, as the Rust twin: with
    squared distances p, q and s = p + q - threshold^2, it holds iff s < 0 or s^2 < 4 p q; in
    float32, the precision of the coordinates as sent.
    """
    x, y = x.astype(np.float32), y.astype(np.float32)
    p, q = _squared_distances(x), _squared_distances(y)
    s = p + q - np.float32(threshold * threshold)
    compatible = (s < 0) | (s * s < 4 * p * q)
    np.fill_diagonal(compatible, False)
    return compatible


def candidates_of(logits: np.ndarray) -> np.ndarray:
    """Candidate indices in seed order: the CANDIDATES / 2 best-scored (ties by index)
    interleaved with an even spread over the others (ascending index, every (L-1)/(M-1)-th).
    The spread keeps the inliers that the network ranks low within reach."""
    ranked = np.lexsort((np.arange(len(logits)), -logits.astype(np.float64)))
    top = ranked[: CANDIDATES // 2]
    rest = np.sort(ranked[CANDIDATES // 2 :])
    room = CANDIDATES - len(top)
    if len(rest) > room:
        rest = rest[np.arange(room) * (len(rest) - 1) // (room - 1)]
    order = []
    for i in range(max(len(top), len(rest))):
        order.extend(part[i] for part in (top, rest) if i < len(part))
    return np.array(order, dtype=np.int64)


def degrees_between(a: np.ndarray, b: np.ndarray) -> float:
    """The angle of the rotation between two, in degrees."""
    return float(np.degrees(np.arccos(np.clip(0.5 * (float(np.sum(a * b)) - 1.0), -1.0, 1.0))))


def _rival(x, y, hypotheses, r, t, threshold) -> Rival | None:
    at = x.mean(0)
    for score, (rr, tt) in hypotheses:  # best first
        degrees = degrees_between(r, rr)
        metres = float(np.linalg.norm((r @ at + t) - (rr @ at + tt)))
        if degrees > RIVAL_DEGREES or metres > RIVAL_THRESHOLDS * threshold:
            return Rival(score / max(msac(x, y, r, t, threshold), np.finfo(float).tiny), degrees, metres)
    return None


def consensus(
    correspondences: np.ndarray,
    logits: np.ndarray,
    threshold: float,
    network: tuple[np.ndarray, np.ndarray] | None = None,
) -> Found | None:
    """correspondences [N, 6] (caller's frame), logits [N], and the network's own estimate
    (R, t) in the caller's frame when it has one -> the answer (`Found`) or None, where its
    `source` is "network" when the network's estimate, polished like the search's picks, either
    verified on its own (then nothing is searched) or won re-ranked last beside them (so a tie
    goes to the search), else "consensus"."""
    x, y = _split(correspondences)
    overlap = Overlap(x, y, OVERLAP_RADIUS * threshold)
    # The network's estimate, polished and scored once: the answer at once where it verifies on
    # its own, else the last contender of the re-ranking (so that a tie goes to the search's).
    contender = None
    if network is not None:
        r, t = _polish(
            x, y, np.asarray(network[0], np.float64), np.asarray(network[1], np.float64), threshold
        )
        support, shares = msac(x, y, r, t, threshold), overlap.forward(r, t) + overlap.backward(r, t)
        if support >= SKIP_SUPPORT * len(x) and 0.5 * shares >= SKIP_OVERLAP:
            return Found(r, t, "network", False, None)
        contender = (r, t, support * shares)
    candidates = candidates_of(logits)
    compatible = compatibility(correspondences[candidates, :3], correspondences[candidates, 3:], threshold)
    seeds = min(SEEDS, len(candidates))
    # Second-order compatibility of each seed with every candidate: shared compatible candidates,
    # counted only where the two are compatible themselves (exact in float32 below 2^24).
    c = compatible.astype(np.float32)
    shared = c[:seeds] * (c[:seeds] @ c)
    hypotheses = []
    for s in range(seeds):
        ranked = np.argsort(-shared[s], kind="stable")[:NEIGHBOURS]
        members = candidates[np.concatenate([[s], ranked[shared[s, ranked] > 0]])]
        if len(members) < MIN_INLIERS:
            continue
        fitted = fit(x[members], y[members])
        if fitted is not None:
            hypotheses.append((msac(x, y, *fitted, threshold), fitted))
    picked = []
    hypotheses.sort(key=lambda h: -h[0])  # stable: ties in seed order
    for _, fitted in hypotheses:
        if all(_distinct(fitted, other, threshold) for other in picked):
            picked.append(fitted)
            if len(picked) == RERANKED:
                break
    best, best_score = None, -1.0
    for fitted in picked:
        r, t = _polish(x, y, *fitted, threshold)
        # Each share of the overlap is at most 1: a fit that cannot win is measured no further.
        support = msac(x, y, r, t, threshold)
        if best is not None and 2.0 * support <= best_score:
            continue
        forward = overlap.forward(r, t)
        if best is not None and support * (forward + 1.0) <= best_score:
            continue
        score = support * (forward + overlap.backward(r, t))
        if score > best_score:
            best, best_score = (r, t, "consensus"), score
    if contender is not None and contender[2] > best_score:
        best = (contender[0], contender[1], "network")
    if best is None:
        return None
    r, t, source = best
    return Found(r, t, source, True, _rival(x, y, hypotheses, r, t, threshold))


def _surface_normals(covariance: np.ndarray) -> np.ndarray:
    """A neighbourhood's adjugate covariance over its trace: n n^T for points on one plane of
    normal n, the two directions across a line shared between them, I / 3 for a blob. A
    polynomial in the covariance, unlike its eigenvectors, so the twins agree to rounding."""
    (a, b, c), (_, d, e), (_, _, f) = covariance
    adjugate = np.array(
        [
            [d * f - e * e, c * e - b * f, b * e - c * d],
            [c * e - b * f, a * f - c * c, b * c - a * e],
            [b * e - c * d, b * c - a * e, a * d - b * b],
        ]
    )
    trace = adjugate[0, 0] + adjugate[1, 1] + adjugate[2, 2]
    return adjugate / trace if trace > 0 else np.zeros((3, 3))


def observability(x: np.ndarray, inside: np.ndarray) -> float:
    """How well the inliers' surfaces pin a translation down: the smallest over the largest
    eigenvalue of the mean of their normals' n n^T (`_surface_normals` of each sampled inlier's
    `SURFACE_NEIGHBOURS` nearest source points, ties by index). 0 where every normal lies in
    one plane (a floor and one wall: a slide along both is not observed), 1 for normals in every
    direction alike; 0 below 3 inliers. The twin of `evidence::observability`."""
    n = len(inside)
    if n < 3:
        return 0.0
    sampled = (
        inside if n <= OBSERVED_INLIERS else inside[(np.arange(OBSERVED_INLIERS) * n) // OBSERVED_INLIERS]
    )
    k = min(SURFACE_NEIGHBOURS, len(x))
    total = np.zeros((3, 3))
    for i in sampled:
        d = x - x[i]
        distance2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
        near = x[np.lexsort((np.arange(len(x)), distance2))[:k]]
        centred = near - near.mean(0)
        total += _surface_normals(centred.T @ centred / k)
    values = np.linalg.eigvalsh(total / len(sampled))
    largest = values.max()
    return float(max(values.min(), 0.0) / largest) if largest > 0 else 0.0


def evidence(
    correspondences: np.ndarray,
    logits: np.ndarray,
    threshold: float,
    found: Found,
    network: tuple[np.ndarray, np.ndarray] | None,
) -> dict:
    """The evidence of an answer, the twin of `solver::evidence::measure` (its module docs say
    what each measure is): a dict of the Rust `Evidence`'s fields."""
    x, y = _split(correspondences)
    r, t = found.rotation, found.translation
    inside = inliers(correspondences, r, t, threshold)
    overlap = Overlap(x, y, OVERLAP_RADIUS * threshold)
    flatness, spread = 0.0, 0.0
    if len(inside) >= 3:
        values = np.linalg.eigvalsh(np.cov(x[inside].T, bias=True))
        largest, smallest = max(values.max(), 0.0), max(values.min(), 0.0)
        if largest > 0:
            flatness, spread = float(np.sqrt(smallest / largest)), float(np.sqrt(largest))
    outside = np.setdiff1d(np.arange(len(x)), inside)
    logit_gap = 0.0
    if len(inside) and len(outside):
        scores = logits.astype(np.float64)
        logit_gap = float(scores[inside].mean() - scores[outside].mean())
    rmse = float(np.sqrt(_squared_residuals(x[inside], y[inside], r, t).mean())) if len(inside) else None
    return {
        "inliers": len(inside),
        "correspondences": len(x),
        "threshold": float(threshold),
        "rival": None if found.rival is None else found.rival._asdict(),
        "overlap": 0.5 * (overlap.forward(r, t) + overlap.backward(r, t)),
        "flatness": flatness,
        "spread": spread,
        "observability": observability(x, inside),
        "network_degrees": 180.0 if network is None else degrees_between(np.asarray(network[0]), r),
        "logit_gap": logit_gap,
        "rmse_share": 1.0 if rmse is None else rmse / threshold,
        "searched": bool(found.searched),
    }


def consensus_or(
    correspondences: np.ndarray, logits: np.ndarray, threshold: float, r: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The service's default answer with (r, t), the network estimator's, as the network's
    hypothesis; (r, t) itself where no hypothesis at all is proper (the service then answers
    `valid: false`, and evaluation scores the network's)."""
    found = consensus(correspondences, logits, threshold, network=(r, t))
    return (found.rotation, found.translation) if found is not None else (r, t)
