"""Constructed correspondence pairs with known answers: the golden files' pairs (export.py) and
the tests'. Unlike the generated scans (generate.py) they are built point by point, so each
isolates one situation: centring far from the origin, a given inlier ratio, a repeated object
whose motion is well supported and wrong."""

from __future__ import annotations

import numpy as np

from training.meshes import uniform_rotation


def synthetic_pair(n: int, seed: int, inlier_ratio: float = 0.3):
    """A pair far from the origin (so centring matters), inliers with 1 cm noise, uniform outliers.

    Returns correspondences [N, 6] float32, R [3, 3], t [3] (y ≈ R x + t), labels [N] uint8.
    """
    rng = np.random.default_rng(seed)
    r = uniform_rotation(rng)
    x = rng.uniform(-1.5, 1.5, size=(n, 3)) + np.array([2.0, -1.0, 3.0])
    t = rng.uniform(-0.5, 0.5, size=3)
    y = x @ r.T + t + rng.normal(scale=0.01, size=(n, 3))
    outliers = rng.random(n) >= inlier_ratio
    y[outliers] = rng.uniform(-1.5, 1.5, size=(outliers.sum(), 3)) + y.mean(0)
    labels = (np.linalg.norm(x @ r.T + t - y, axis=1) < 0.1).astype(np.uint8)
    return np.concatenate([x, y], 1).astype(np.float32), r, t, labels


def twin_box_pair(seed: int):
    """A scene where the best-supported motion is wrong: a floor, clutter and two identical boxes
    2 m apart. Every point of the first box is matched to its twin in the second (100
    correspondences that agree on a motion 2 m off), 35 floor and clutter points to themselves
    (the true motion), the rest to other scene points at random; each scene point is a target
    once, so the endpoints sample both scans. MSAC alone prefers the twin motion; the scans'
    overlap does not (`training/consensus.py`).

    Returns correspondences [N, 6] float32, R [3, 3], t [3] (y ≈ R x + t).
    """
    rng = np.random.default_rng(seed)
    floor = np.c_[rng.uniform(0, 4, size=(300, 2)), np.zeros(300)]
    clutter = rng.uniform([0, 0, 0], [4, 4, 2], size=(100, 3))
    faces = rng.integers(0, 3, size=100)  # a point on one of three faces of a 0.5 m cube
    box = rng.uniform(0, 0.5, size=(100, 3))
    box[np.arange(100), faces] = 0.5
    box_a = box + [1.0, 1.0, 0.0]
    scene = np.concatenate([floor, clutter, box_a, box_a + [2.0, 0.0, 0.0]])
    r, t = uniform_rotation(rng), rng.uniform(-0.5, 0.5, size=3)
    target = scene @ r.T + t + rng.normal(scale=0.003, size=scene.shape)
    a, b = np.arange(400, 500), np.arange(500, 600)
    match = np.arange(len(scene))
    match[a] = b
    true = rng.choice(400, size=35, replace=False)
    rest = np.setdiff1d(np.arange(len(scene)), np.concatenate([a, true]))
    match[rest] = rng.permutation(np.setdiff1d(np.arange(len(scene)), np.concatenate([b, true])))
    return np.concatenate([scene, target[match]], 1).astype(np.float32), r, t


def spread_pair(n: int, seed: int, half_width_m: float = 400.0, inlier_ratio: float = 0.3):
    """A pair whose source x coordinates spread over ±`half_width_m`, each at least half the even
    spacing (2 * half_width_m / n) from the next, otherwise as `synthetic_pair`: a graph whose
    logits follow x alone (the nan-network fixture's, log(1000 + x0)) then ranks every
    correspondence apart by far more than float32 rounding on any CPU, so the consensus's answer
    on it is pinned; on an indoor pair those logits tie within ulps.

    Returns correspondences [N, 6] float32, R [3, 3], t [3] (y ≈ R x + t), labels [N] uint8.
    """
    rng = np.random.default_rng(seed)
    spacing = 2 * half_width_m / n
    x0 = -half_width_m + spacing * (np.arange(n) + 0.5) + rng.uniform(-spacing / 4, spacing / 4, size=n)
    x = np.c_[rng.permutation(x0), rng.uniform(-half_width_m, half_width_m, size=(n, 2))]
    r = uniform_rotation(rng)
    t = rng.uniform(-5.0, 5.0, size=3)
    y = x @ r.T + t + rng.normal(scale=0.01, size=(n, 3))
    outliers = rng.random(n) >= inlier_ratio
    y[outliers] = rng.uniform(-half_width_m, half_width_m, size=(outliers.sum(), 3)) + t
    labels = (np.linalg.norm(x @ r.T + t - y, axis=1) < 0.1).astype(np.uint8)
    return np.concatenate([x, y], 1).astype(np.float32), r, t, labels
