"""The consensus estimator (the service's default; its Rust twin is pinned by the golden file)."""

import numpy as np

from training.consensus import SplitMix64, consensus
from training.export import synthetic_pair


def test_splitmix64_is_the_standard_sequence():
    rng = SplitMix64(0)
    assert [rng.next() for _ in range(3)] == [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F]


def test_recovers_the_transform_from_weakly_informative_logits():
    for seed in range(3):
        corr, r, t, labels = synthetic_pair(1000, seed=seed, inlier_ratio=0.2)
        rng = np.random.default_rng(seed)
        logits = rng.normal(size=len(labels)) + labels  # leans towards inliers, no more
        found = consensus(corr, logits.astype(np.float32), 0.1)
        assert found is not None
        r_est, t_est = found
        assert np.abs(r_est - r).max() < 5e-3
        assert np.abs(t_est - t).max() < 5e-3


def test_is_deterministic_and_reports_degenerate_input():
    corr, *_ = synthetic_pair(300, seed=4)
    logits = np.linspace(1, -1, 300, dtype=np.float32)
    first, second = consensus(corr, logits, 0.1), consensus(corr, logits, 0.1)
    assert np.array_equal(first[0], second[0]) and np.array_equal(first[1], second[1])
    line = np.repeat(np.linspace(0, 1, 50)[:, None], 6, 1).astype(np.float32)  # collinear points
    assert consensus(line, np.ones(50, np.float32), 0.1) is None
