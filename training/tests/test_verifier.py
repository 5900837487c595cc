"""The verifier's training and calibration (training/verifier.py) and its twin of the evidence."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from training import verifier as V
from training.consensus import consensus, evidence

ROOT = Path(__file__).resolve().parents[2]


def test_features_are_named_and_ordered_as_the_service_computes_them():
    rust = (ROOT / "src/core/verdict.rs").read_text()
    listed = re.search(r"pub const FEATURES: \[&str; \d+\] = \[(.*?)\];", rust, re.DOTALL).group(1)
    # The scans route's section reads them all; a pair section all but the free space.
    assert tuple(re.findall(r'"(\w+)"', listed)) == V.SCAN_FEATURES
    assert V.SCAN_FEATURES[:-1] == V.FEATURES and V.SCAN_FEATURES[-1] == "log_free_space"


def test_an_answer_from_scans_has_its_free_space_as_a_twelfth_feature():
    e = {
        "inliers": 300, "correspondences": 2560, "threshold": 0.1, "rival": None, "overlap": 0.5,
        "flatness": 0.2, "spread": 2.0, "observability": 0.3, "network_degrees": 1.0,
        "logit_gap": 4.0, "searched": True, "rmse_share": 0.5,
    }  # fmt: skip
    assert len(V.features(e)) == len(V.FEATURES)
    x = V.features({**e, "free_space": 0.25})
    assert len(x) == len(V.SCAN_FEATURES) and np.isclose(x[-1], np.log(0.26))
    assert np.array_equal(x[:-1], V.features(e))


def test_the_shipped_default_card_carries_verifiers_this_code_reads():
    card = json.loads((ROOT / "model/detarnet-indoor-small.json").read_text())
    for name, names in (("verifier", V.FEATURES), ("scans_verifier", V.SCAN_FEATURES)):
        section = card[name]
        assert tuple(section["features"]) == names
        assert 0.0 < section["min_confidence"] <= section.get("second_pass_min_confidence", 1.0) <= 1.0
        for key in ("mean", "scale", "weights", "right_mean"):
            assert len(section[key]) == len(names)
        assert section["tolerance"] == V.TOLERANCE


def test_logistic_regression_recovers_the_weights_it_was_drawn_from():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20000, 3))
    truth = np.array([1.5, -2.0, 0.0])
    y = (rng.random(len(x)) < 1 / (1 + np.exp(-(x @ truth + 0.5)))).astype(float)
    weights, bias = V.fit_logistic(x, y, ridge=1e-6)
    assert np.abs(weights - truth).max() < 0.1 and abs(bias - 0.5) < 0.1


def test_calibration_error_is_small_for_calibrated_and_large_for_overconfident_scores():
    rng = np.random.default_rng(1)
    p = rng.random(50000)
    right = rng.random(len(p)) < p
    assert V.calibration(p, right)["ece"] < 0.01
    assert V.calibration(np.sqrt(p), right)["ece"] > 0.1


def test_the_ece_of_chance_shrinks_with_the_answers_and_flags_a_miscalibrated_set():
    rng = np.random.default_rng(2)
    few, many = rng.random(30), rng.random(3000)
    assert V.calibrated_ece(few)["median"] > 3 * V.calibrated_ece(many)["median"]
    assert V.calibrated_ece(few)["p95"] > V.calibrated_ece(few)["median"]
    # 300 answers said 0.9 of which half are right: far beyond what chance gives a calibrated set.
    said = np.full(300, 0.9)
    assert V.calibration(said, np.arange(300) % 2 == 0)["ece"] > 4 * V.calibrated_ece(said)["p95"]


def test_the_operating_point_is_the_lowest_confidence_that_meets_the_target():
    confidence = np.array([0.1, 0.2, 0.3, 0.6, 0.9, 0.95])
    gross = np.array([True, True, True, False, False, False])
    judged = np.ones(6, bool)
    assert V.operating_point(confidence, judged, gross, 0.0) == 0.31
    assert V.operating_point(confidence, judged, gross, 0.4) == 0.11
    # An answer a gate stopped is never valid, whatever its confidence.
    judged[1:3] = False
    assert V.operating_point(confidence, judged, gross, 0.0) == 0.11
    assert V.operating_point(np.zeros(3), np.ones(3, bool), np.ones(3, bool), 0.0) == 1.0


def _two_motions(n=900, seed=0):
    """A third of the rows under one motion, a third under another 40 degrees away, the rest
    random (the Rust test's scene, tests/verdict_api.rs)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform([0, 0, 0], [3, 2, 2.5], size=(n, 3))

    def rz(deg):
        c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])

    y = x[rng.permutation(n)]
    y[0::3] = x[0::3] @ rz(10).T + [0.2, 0.1, 0.0]
    y[1::3] = x[1::3] @ rz(50).T + [0.2, 0.1, 0.0]
    return np.hstack([x, y]).astype(np.float32)


def test_the_rival_of_an_answer_is_the_other_motion_with_all_its_support():
    corr = _two_motions()
    logits = np.random.default_rng(3).normal(size=len(corr)).astype(np.float32)
    found = consensus(corr, logits, 0.1)
    assert found.searched and found.rival is not None
    assert abs(found.rival.degrees - 40.0) < 0.5
    assert 0.9 < found.rival.support < 1.1
    e = evidence(corr, logits, 0.1, found, None)
    assert e["inliers"] == 300 and e["network_degrees"] == 180.0
    assert V.gated(e)  # as ambiguous: max_rival_support


def test_a_floor_is_flat_and_a_room_is_not():
    rng = np.random.default_rng(4)
    x = rng.uniform([0, 0, 0], [3, 2, 2.5], size=(500, 3))
    for points, flat in ((x * [1, 1, 0], True), (x, False)):
        corr = np.hstack([points, points + [0.3, 0, 0]]).astype(np.float32)
        logits = np.ones(len(corr), np.float32)
        found = consensus(corr, logits, 0.1)
        e = evidence(corr, logits, 0.1, found, None)
        assert (e["flatness"] < 1e-6) == flat and e["spread"] > 0.5
        assert V.gated(e) == flat


def test_a_floor_and_a_wall_leave_a_slide_unobserved_and_a_corner_does_not():
    """The Rust test's scene (`evidence::tests`): a 5 cm grid on a floor and a wall, then a second
    wall closing the corner."""
    from training.consensus import observability

    k = np.arange(400)
    along, across = (k % 20) * 0.05, (k // 20) * 0.05
    floor = np.stack([0.05 + across, along, 0 * k], 1)
    wall = np.stack([0 * k, along, 0.05 + across], 1)
    second = np.stack([0.05 + across, 0 * k, 0.05 + along], 1)
    two = np.stack([floor, wall], 1).reshape(-1, 3)
    assert observability(two, np.arange(len(two))) < 0.01
    three = np.vstack([two, second])
    assert observability(three, np.arange(len(three))) > 0.5
    assert observability(three, np.arange(2)) == 0.0


def test_an_ablation_fits_and_judges_without_the_feature_it_drops():
    rng = np.random.default_rng(5)
    rows = []
    for i in range(400):
        good = i % 2 == 0
        e = {
            "inliers": int(rng.integers(200, 400) if good else rng.integers(20, 60)),
            "correspondences": 2560,
            "threshold": 0.1,
            "rival": {"support": float(rng.uniform(0.1, 0.5) if good else rng.uniform(0.5, 0.85))},
            "overlap": float(rng.uniform(0.1, 0.4)),
            "flatness": float(rng.uniform(0.1, 0.5)),
            "spread": float(rng.uniform(1, 3)),
            "observability": float(rng.uniform(0.2, 0.6) if good else rng.uniform(0.0, 0.1)),
            "network_degrees": float(rng.uniform(0, 5)),
            "logit_gap": float(rng.normal(4, 1)),
            "searched": True,
            "rmse_share": float(rng.uniform(0.3, 0.7)),
        }
        rows.append({"evidence": e, "re": 1.0 if good else 30.0, "te": 0.05 if good else 2.0})
    names = tuple(f for f in V.FEATURES if f != "log_observability")
    ablated = V.Verifier.fit(rows, names=names)
    assert ablated.section["features"] == list(names) and len(ablated.weights) == len(names)
    full = V.Verifier.fit(rows)
    right, _ = V.outcome(rows)
    for verifier in (ablated, full):
        confidence = verifier.confidence(rows)
        assert confidence[right].mean() > 0.9 and confidence[~right].mean() < 0.1


def test_a_regime_card_sets_what_is_right_and_grossly_wrong():
    """An outdoor card's regime (5 deg, 60 cm) judges its answers; without one, the paper's 15 cm."""
    card = {
        "regime": {
            "right": [
                {"rotation_deg": 5.0, "translation_m": 0.6},
                {"rotation_deg": 5.0, "translation_m": 0.15},
            ]
        }
    }
    rows = [{"re": 1.0, "te": te} for te in (0.1, 0.4, 1.0, 1.3)] + [{"re": 11.0, "te": 0.1}]
    right, gross = V.outcome(rows, V.tolerance_of(card))
    assert right.tolist() == [True, True, False, False, False]
    assert gross.tolist() == [False, False, False, True, True]
    right, gross = V.outcome(rows, V.tolerance_of({}))
    assert right.tolist() == [True, False, False, False, False]
    assert gross.tolist() == [False, True, True, True, True]


def test_a_scan_pairs_correspondences_are_scored_in_chunks_as_the_scans_route_scores_them():
    # More rows than the network's N: a full chunk, then a short one filled up with its own
    # rows again. The stand-in network's logit of a row is its centred source x, so each row's
    # logit shows which chunk's centre it was scored against; its translation is the exact one
    # in its chunk's centred frame, so the estimate is the true motion.
    import torch

    from training.features import N_CORR
    from training.metrics import rotation_error_deg
    from training.model import centre

    rng = np.random.default_rng(3)
    rotation = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    rotation *= np.linalg.det(rotation)
    translation = np.array([0.4, -1.0, 2.0])
    x = rng.uniform(-2, 2, size=(N_CORR + 7, 3))
    pair = np.hstack([x, x @ rotation.T + translation]).astype(np.float32)

    def network(centred: torch.Tensor):
        r = torch.from_numpy(rotation.astype(np.float32))
        t = (centred[..., 3:] - centred[..., :3] @ r.T).mean(1)
        return t, centred[..., 0].clone()

    logits, (r, t) = V.scan_network(network, pair, "per_cloud_mean")
    assert logits.shape == (N_CORR + 7,)
    first = centre(torch.from_numpy(pair[None, :N_CORR]), "per_cloud_mean")[0][0, :, 0].numpy()
    np.testing.assert_allclose(logits[:N_CORR], first, atol=1e-5)
    tail = pair[N_CORR:][np.arange(N_CORR) % 7]
    second = centre(torch.from_numpy(tail[None]), "per_cloud_mean")[0][0, :7, 0].numpy()
    np.testing.assert_allclose(logits[N_CORR:], second, atol=1e-5)
    assert rotation_error_deg(rotation, r) < 0.05  # float32 throughout
    np.testing.assert_allclose(t, translation, atol=1e-3)


def test_cached_scan_answers_are_measured_again_under_a_new_measure_of_the_free_space(tmp_path, monkeypatch):
    # A cache written under another measure, whose rows kept the motion they were answered
    # with: the free space is measured again from it, with no network and no consensus.
    from training.free_space import MEASURE, Scene
    from training.tests.test_free_space import wall

    monkeypatch.setenv("DETARNET_CACHE", str(tmp_path))
    card, onnx = {"voxel_size_m": 0.05, "inlier_threshold_m": 0.1}, Path("no-such-model.onnx")
    (tmp_path / "data" / "walls").mkdir(parents=True)
    np.savez(tmp_path / "data" / "walls" / "pair-00000.npz", transform=np.eye(4))
    kept = tmp_path / "verifier" / "scans-walls-0.05"
    kept.mkdir(parents=True)
    np.savez(kept / "pair-00000-voxels.npz", source=wall(3.0), target=wall(3.0))
    nearer = [-0.5, 0.0, 0.0]
    row = {"evidence": {"free_space": -1.0}, "rotation": np.eye(3).tolist(), "translation": nearer}
    cache = tmp_path / "verifier" / "scans-walls-no-such-model-net.json"
    cache.write_text(json.dumps({"free_space_measure": "another", "rows": [row]}))
    found = V.scan_answers("walls", onnx, card, "net")
    expected = Scene(wall(3.0), wall(3.0), 0.05).contradicted(np.eye(3), np.array(nearer), 0.1)
    assert found["rows"][0]["evidence"]["free_space"] == expected > 0.9
    assert json.loads(cache.read_text())["free_space_measure"] == MEASURE
