"""Raw scan pairs: the saved transform really maps source onto target, and (when the release
binary is built) the offline registration runs on a saved pair."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from training import scanpairs as SP
from training.depthcam import voxel_average
from training.meshes import axis_angle

TINY = {
    "n_frames": 60,
    "render_every": 3,
    "fragment_frames": [24, 24],
    "fragment_stride": 12,
    "fragment_fraction": 0.5,
    "frame_gap": [6, 15],
    "image_scale": 0.25,
    "min_points": 50,
}


def _overlap(src: np.ndarray, tgt: np.ndarray, t: np.ndarray, r: float = 0.1) -> float:
    """Share of (5 cm voxelised) source points within r of the target after t."""
    s, _ = voxel_average(src, 0.05)
    d, _ = cKDTree(tgt).query(s @ t[:3, :3].T + t[:3, 3])
    return float(np.mean(d < r))


@pytest.fixture(scope="module")
def pair_dir(tmp_path_factory):
    """Two pairs of one tiny scene, written through the CLI into a temporary cache."""
    root = tmp_path_factory.mktemp("cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DETARNET_CACHE", str(root))
        cfg = json.dumps(TINY)
        SP.main(
            [
                "generate",
                "--set",
                "tiny",
                "--seed",
                "9100",
                "--pairs",
                "2",
                "--per-scene",
                "2",
                "--override",
                cfg,
            ]
        )
    return root / "data" / "tiny"


def test_transform_maps_source_onto_target(pair_dir):
    paths = sorted(pair_dir.glob("pair-*.npz"))
    assert len(paths) == 2
    kinds = set()
    for p in paths:
        z = np.load(p)
        assert z["source"].dtype == np.float32 and z["source"].shape[1] == 3
        assert z["transform"].dtype == np.float64 and z["transform"].shape == (4, 4)
        t = z["transform"]
        kinds.add(int(z["kind"]))
        at_truth = _overlap(z["source"], z["target"], t)
        off = t.copy()
        off[:3, :3] = axis_angle(np.array([0.3, 1.0, 0.2]), np.deg2rad(15)) @ t[:3, :3]
        off[:3, 3] += 0.3
        assert at_truth > 0.8 * z["overlap"] and at_truth > 0.1, (at_truth, float(z["overlap"]))
        assert at_truth > 2 * _overlap(z["source"], z["target"], off)
        assert 0 < z["inlier_ratio"] <= 1 and z["overlap"] > 0
    assert kinds == {0, 1}  # one fragment pair, then one frame pair


@pytest.mark.skipif(not SP.BINARY.exists(), reason="target/release/detarnet not built")
def test_binary_registers_a_pair(pair_dir, tmp_path):
    z = np.load(max(pair_dir.glob("pair-*.npz")))
    np.save(tmp_path / "s.npy", z["source"])
    np.save(tmp_path / "t.npy", z["target"])
    t, dt, _ = SP.register(
        str(tmp_path / "s.npy"), str(tmp_path / "t.npy"), SP.SETTINGS["correspondences-only"]
    )
    assert np.all(np.isfinite(t)) and dt > 0
    assert np.allclose(t[3], [0, 0, 0, 1])
    assert np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-4)


@pytest.mark.skipif(not SP.BINARY.exists(), reason="target/release/detarnet not built")
def test_the_scans_routes_correspondences_and_first_answer_come_from_the_binary(pair_dir):
    from pathlib import Path

    z = np.load(max(pair_dir.glob("pair-*.npz")))
    rows = SP.correspondences(z["source"], z["target"], 0.05)
    # The network's sampled N first, then the other matches, within the service's cap.
    assert rows.dtype == np.float32 and rows.shape[1] == 6
    assert SP.N_CORR <= len(rows) <= SP.MAX_CANDIDATES
    onnx = Path(SP.__file__).resolve().parents[1] / "model" / "detarnet-indoor-small.onnx"
    answer = SP.served(z["source"], z["target"], 0.05, onnx)
    assert answer["search_pass"] == "first"
    assert answer["scans"]["correspondences"] == len(rows)
    assert np.asarray(answer["transform"]).shape == (4, 4)
