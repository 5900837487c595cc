from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from training import evaluate
from training.evaluate import open3d_pair
from training.metrics import rotation_error_deg

MODEL = Path(__file__).resolve().parents[2] / "model" / "detarnet-indoor-small.onnx"


def room_correspondences(seed: int, inlier_share: float, n: int = 2560):
    """Correspondences in a 5 x 4 x 2.8 m room: a share of them moved by a known motion (1 cm
    noise), the rest pointing anywhere in the room."""
    rng = np.random.default_rng(seed)
    room = np.array([5.0, 4.0, 2.8])
    x = rng.uniform(0, room, (n, 3))
    angle = np.radians(40)
    r = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    t = np.array([0.8, -0.3, 0.1])
    y = x @ r.T + t + rng.normal(0, 0.01, (n, 3))
    outlier = rng.random(n) >= inlier_share
    y[outlier] = rng.uniform(0, room, (outlier.sum(), 3))
    return np.hstack([x, y]).astype(np.float32), r, t


@pytest.mark.parametrize("seed", range(3))
def test_fgr_baseline_narrows_to_the_threshold_in_metres(seed):
    # With Open3D's Python defaults (no graduated non-convexity, threshold relative to the clouds'
    # size) these pairs came out 16-24 cm off; FGR as its paper runs it fits the 10% inliers.
    corr, r, t = room_correspondences(seed, inlier_share=0.1)
    r_fgr, t_fgr, _ = open3d_pair("fgr", corr, threshold=0.1)
    assert rotation_error_deg(r, r_fgr) < 0.5
    assert np.linalg.norm(t_fgr - t) < 0.02


def test_logit_sources_replace_the_networks_ranking():
    logits = np.linspace(-3, 3, 50).astype(np.float32)
    labels = (np.arange(50) % 7 == 0).astype(np.float32)
    assert evaluate.replaced_logits("net", 3, logits, labels) is logits
    noise = evaluate.replaced_logits("noise", 3, logits, labels)
    np.testing.assert_array_equal(
        noise, evaluate.replaced_logits("noise", 3, -logits, None)
    )  # ignores the net
    assert not np.array_equal(noise, evaluate.replaced_logits("noise", 4, logits, None))  # per pair
    other_seed = evaluate.replaced_logits("noise1", 3, logits, None)
    assert not np.array_equal(noise, other_seed)
    np.testing.assert_array_equal(other_seed, evaluate.replaced_logits("noise1", 3, logits, None))
    perfect = evaluate.replaced_logits("labels", 3, logits, labels)
    np.testing.assert_array_equal(perfect > 0, labels > 0)


def test_paired_rows_compare_the_network_with_each_replacement_and_noise_with_noise():
    outcomes = {
        "detarnet-consensus": [1, 1, 1, 0],
        "detarnet-network": [0, 0, 0, 0],
        "detarnet-consensus, noise logits": [1, 0, 0, 0],
        "detarnet-consensus, noise1 logits": [1, 1, 0, 0],
        "detarnet-consensus, labels logits": [1, 1, 1, 1],
    }
    paired = evaluate.paired_rows({k: np.array(v, dtype=bool) for k, v in outcomes.items()})
    assert set(paired) == {"net vs noise", "net vs noise1", "net vs labels", "noise vs noise1"}
    assert (paired["net vs noise"]["only_first"], paired["net vs noise"]["only_second"]) == (2, 0)
    assert (paired["net vs labels"]["only_first"], paired["net vs labels"]["only_second"]) == (0, 1)
    assert (paired["noise vs noise1"]["only_first"], paired["noise vs noise1"]["only_second"]) == (0, 1)


def test_evaluation_reports_outcomes_pairings_and_the_ranking(synthetic_cache, tmp_path, monkeypatch):
    out = tmp_path / "val.json"
    argv = ["evaluate", "--set", "val", "--onnx", str(MODEL), "--pairs", "16", "--baseline-pairs", "0"]
    argv += ["--logits", "net,noise,noise1,labels", "--threads", "1", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    evaluate.main()
    report = json.loads(out.read_text())
    for name, method in report["methods"].items():
        outcomes = report["outcomes"][name]
        assert len(outcomes) == 16 and set(outcomes) <= {"0", "1"}
        assert method["recall"] == pytest.approx(outcomes.count("1") / 16), name
    assert set(report["paired"]) == {"net vs noise", "net vs noise1", "net vs labels", "noise vs noise1"}
    net, noise = (
        report["outcomes"]["detarnet-consensus"],
        report["outcomes"]["detarnet-consensus, noise logits"],
    )
    only_net = sum(a == "1" and b == "0" for a, b in zip(net, noise, strict=True))
    assert report["paired"]["net vs noise"]["only_first"] == only_net
    assert 0.0 <= report["ranking"]["all pairs"]["precision_at_64"] <= 1.0


def test_pooled_runs_count_every_pair_of_every_run_once(tmp_path):
    def run(name, net, noise):
        out = tmp_path / f"{name}.json"
        outcomes = {"detarnet-consensus": net, "detarnet-consensus, noise logits": noise}
        out.write_text(json.dumps({"set": name, "outcomes": outcomes}))
        return out

    pool = evaluate.pooled([run("a", "1101", "1010"), run("b", "11", "01")])
    assert pool["sets"] == ["a", "b"] and pool["pairs"] == 6
    assert pool["recall"] == {
        "detarnet-consensus": pytest.approx(5 / 6),
        "detarnet-consensus, noise logits": 0.5,
    }
    assert (pool["paired"]["net vs noise"]["only_first"], pool["paired"]["net vs noise"]["only_second"]) == (
        3,
        1,
    )
