"""The consensus estimator (the service's default; its Rust twin is pinned by the golden file)."""

import json

import numpy as np

from training.consensus import (
    CANDIDATES,
    SKIP_SUPPORT,
    Overlap,
    _polish,
    candidates_of,
    compatibility,
    consensus,
    msac,
)
from training.constructed import synthetic_pair, twin_box_pair
from training.golden import (
    CONSENSUS_GOLDEN,
    TWIN_GOLDEN,
    consensus_case,
    stored_consensus_answer,
)


def test_compatibility_is_distance_preservation():
    corr, *_ = synthetic_pair(40, seed=1, inlier_ratio=1.0)
    x, y = corr[:, :3].astype(np.float64), corr[:, 3:].astype(np.float64)
    exact = compatibility(x, y, 0.1)
    assert exact.sum() == 40 * 39 and not exact.diagonal().any()
    y[0] += [0.5, 0.0, 0.0]  # one target moved: it keeps few of its distances
    moved = compatibility(x, y, 0.1)
    assert moved[0].sum() < 10 and moved[1:, 1:].all(where=~np.eye(39, dtype=bool))
    assert np.array_equal(moved, moved.T)


def test_recovers_the_transform_from_weakly_informative_logits():
    for seed in range(3):
        corr, r, t, labels = synthetic_pair(1000, seed=seed, inlier_ratio=0.2)
        rng = np.random.default_rng(seed)
        logits = rng.normal(size=len(labels)) + labels  # leans towards inliers, no more
        found = consensus(corr, logits.astype(np.float32), 0.1)
        assert found is not None
        r_est, t_est, _ = found[:3]
        assert np.abs(r_est - r).max() < 5e-3
        assert np.abs(t_est - t).max() < 5e-3


def test_rigidity_finds_a_few_inliers_that_the_logits_do_not_rank():
    corr, r, t, labels = synthetic_pair(1000, seed=7, inlier_ratio=0.04)
    logits = np.random.default_rng(7).normal(size=len(labels)).astype(np.float32)  # no information
    r_est, t_est, _ = consensus(corr, logits, 0.1)[:3]
    # ~35 inliers with 1 cm noise, 3 m from the origin: a few millimetres is what they determine.
    assert np.abs(r_est - r).max() < 1e-2
    assert np.abs(t_est - t).max() < 3e-2


def test_a_network_estimate_that_verifies_is_taken_without_a_search():
    corr, r, t, labels = synthetic_pair(1000, seed=5, inlier_ratio=0.5)
    logits = np.random.default_rng(5).normal(size=len(labels)).astype(np.float32)  # no help
    r_net, t_net = r, t + [0.02, 0.0, 0.0]
    x, y = corr[:, :3].astype(np.float64), corr[:, 3:].astype(np.float64)
    polished = _polish(x, y, r_net, t_net, 0.1)
    assert msac(x, y, *polished, 0.1) >= SKIP_SUPPORT * len(x)
    r_est, t_est, source = consensus(corr, logits, 0.1, network=(r_net, t_net))[:3]
    assert source == "network"
    assert np.array_equal(r_est, polished[0]) and np.array_equal(t_est, polished[1])
    # A wrong estimate with the support but not the overlap (the twin box) goes to the search.
    twins, r_twins, t_twins = twin_box_pair(seed=12)
    noise = np.random.default_rng(12).normal(size=len(twins)).astype(np.float32)
    twin_motion = (r_twins, t_twins + r_twins @ [2.0, 0.0, 0.0])
    _, _, source = consensus(twins, noise, 0.1, network=twin_motion)[:3]
    assert source == "consensus"


def test_is_deterministic_and_reports_degenerate_input():
    corr, *_ = synthetic_pair(300, seed=4)
    logits = np.linspace(1, -1, 300, dtype=np.float32)
    first, second = consensus(corr, logits, 0.1), consensus(corr, logits, 0.1)
    assert np.array_equal(first[0], second[0]) and np.array_equal(first[1], second[1])
    line = np.repeat(np.linspace(0, 1, 50)[:, None], 6, 1).astype(np.float32)  # collinear points
    assert consensus(line, np.ones(50, np.float32), 0.1) is None


def test_the_committed_twin_pairs_are_what_this_estimator_answers():
    # The generated held-out pairs with the shipped model's logits; the Rust side is
    # solver::tests::consensus_matches_its_python_twin_on_generated_held_out_pairs.
    committed = json.loads(TWIN_GOLDEN.read_text())
    assert len(committed["cases"]) >= 24
    assert {case["set"] for case in committed["cases"]} == {"hard-fragments", "hard-gap50", "paper-test"}
    for case in committed["cases"]:
        fresh = stored_consensus_answer(case)
        assert fresh["inliers"] == case["inliers"] and fresh["source"] == case["source"]
        for key in ("rotation", "translation"):
            assert np.abs(np.array(fresh[key]) - np.array(case[key])).max() < committed["tolerance"]


def test_the_committed_consensus_golden_file_is_what_this_estimator_answers():
    committed = json.loads(CONSENSUS_GOLDEN.read_text())
    fresh = consensus_case()
    for old, new in zip(committed["cases"], fresh["cases"], strict=True):
        assert old["inliers"] == new["inliers"] and old["source"] == new["source"]
        # Near the truth by what the inliers determine: 11 of them with 1 cm noise, 3 m from the
        # origin, fix the translation to a few centimetres (the third case).
        for key, near in (("rotation", 1e-2), ("translation", 3e-2)):
            assert np.abs(np.array(old[key]) - np.array(new[key])).max() < committed["tolerance"]
            assert np.abs(np.array(new[key]) - np.array(new["truth"][key])).max() < near


def test_overlap_overrules_the_better_supported_twin_motion():
    corr, r, t = twin_box_pair(seed=3)
    x, y = corr[:, :3].astype(np.float64), corr[:, 3:].astype(np.float64)
    twin_t = t + r @ np.array([2.0, 0.0, 0.0])  # the first box onto the second
    assert msac(x, y, r, twin_t, 0.1) > 2 * msac(x, y, r, t, 0.1)
    overlap = Overlap(x, y, 0.03)
    assert overlap(r, t) == 2.0 and overlap(r, twin_t) < 0.5
    logits = np.random.default_rng(3).normal(size=len(corr)).astype(np.float32)
    r_est, t_est, _ = consensus(corr, logits, 0.1)[:3]
    assert np.abs(r_est - r).max() < 1e-2 and np.abs(t_est - t).max() < 1e-2


def test_overlap_counts_distinct_points_within_the_radius():
    x = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    y = np.array([[0.0, 0, 0], [0, 0, 0], [-0.0, 0, 0], [3, 0, 0]])  # the Rust twin's test
    overlap = Overlap(x, y, 0.1)
    assert len(overlap.target) == 2
    assert overlap(np.eye(3), np.zeros(3)) == 0.5 + 1.0


def test_candidates_interleave_the_best_with_a_spread_over_the_rest():
    # The same expectations as the Rust twin's test.
    logits = np.arange(3000, dtype=np.float32)  # the best are the last 512 indices
    order = candidates_of(logits)
    assert len(order) == CANDIDATES == len(set(order.tolist()))
    assert order[:4].tolist() == [2999, 0, 2998, 4] and order[-1] == 2487
    small = candidates_of(logits[:600])
    assert len(small) == 600 and small[:3].tolist() == [599, 0, 598]
    assert (small[176], small[599]) == (511, 88)  # the spread (0..88) runs out first


def test_the_networks_hypothesis_wins_only_where_it_is_right():
    cases = consensus_case()["cases"]
    assert [case["source"] for case in cases] == ["consensus", "consensus", "network"]
    # Where only the network's hypothesis holds the inliers, the search alone misses them.
    few = cases[2]
    corr, logits = np.array(few["correspondences"], np.float32), np.array(few["logits"], np.float32)
    alone = consensus(corr, logits, 0.1)
    truth = np.array(few["truth"]["rotation"])
    assert alone is None or np.abs(alone[0] - truth).max() > 1e-2
    assert np.abs(np.array(few["rotation"]) - truth).max() < 1e-2
