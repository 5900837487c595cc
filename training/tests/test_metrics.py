from __future__ import annotations

import numpy as np
import pytest

from training.meshes import random_rotation
from training.metrics import (
    paired_outcomes,
    ranking_quality,
    rotation_error_deg,
    summarize,
    translation_error,
)


def test_rotation_error_of_a_known_angle():
    r = random_rotation(np.random.default_rng(0), 0.0)
    assert rotation_error_deg(r, r) == pytest.approx(0.0, abs=1e-5)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    assert rotation_error_deg(np.eye(3), rz) == pytest.approx(30.0)


def test_summary_recall_and_map():
    re = np.array([0.0, 1.0, 6.0, np.nan])
    te = np.array([0.0, 0.10, 0.01, 0.0])
    s = summarize(re, te)
    assert s["recall"] == 0.5  # (6 deg) and (NaN) miss
    assert s["mre_deg"] == pytest.approx((0 + 1 + 6 + 180) / 4)
    # pair 0 counts for every i >= 1, pair 1 needs 0.1 i > 1 and 0.003 i > 0.1, i.e. i >= 34
    assert s["map"] == pytest.approx(100 * (49 + 16) / (4 * 50))
    assert translation_error([0, 0, 0], [3, 4, 0]) == 5.0


def test_paired_outcomes_count_discordant_pairs_and_test_them():
    a = np.array([1, 1, 1, 1, 1, 1, 0, 1, 0, 0], dtype=bool)
    b = np.array([0, 0, 0, 0, 0, 1, 1, 1, 0, 0], dtype=bool)
    out = paired_outcomes(a, b)
    assert (out["only_first"], out["only_second"]) == (5, 1)
    # 6 discordant pairs split 5 / 1: P(X <= 1) = 7 / 64 for X ~ Bin(6, 1/2), two-sided twice that
    assert out["sign_test_p"] == pytest.approx(14 / 64)
    assert paired_outcomes(a, a) == {"only_first": 0, "only_second": 0, "sign_test_p": 1.0}


def test_ranking_quality_reads_the_top_of_the_ranking():
    labels = np.array([[1, 0, 1, 0, 0, 0], [0, 0, 0, 0, 0, 0]])
    logits = np.array([[5.0, 4.0, 0.0, 1.0, -1.0, -2.0], [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]])
    q = ranking_quality(logits, labels, top=2, share_of=3)
    # pair 0: top 2 = {0, 1}, one inlier; top 3 = {0, 1, 3} holds one of its two. Pair 1: none.
    assert q == {"precision_at_2": pytest.approx(0.25), "inliers_in_top_3": pytest.approx(0.25)}
