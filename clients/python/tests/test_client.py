"""The client against the real release server on free loopback ports (bench/server.py starts it)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "clients" / "python"))
from detarnet_client import Client, RegistrationError
from server import Server

GOLDEN = json.loads((ROOT / "tests" / "golden" / "detarnet-indoor-small.json").read_text())


@pytest.fixture(scope="module")
def client():
    with Server(["--default-model", GOLDEN["model"]], log=Path("/tmp/detarnet-client-test.log")) as server:
        yield Client(f"http://127.0.0.1:{server.http}")


def test_the_golden_pair_comes_back_as_a_4x4_transformation(client):
    answer = client.register(np.array(GOLDEN["correspondences"], np.float32))
    assert answer.valid and answer.reason is None and answer.model["name"] == GOLDEN["model"]
    assert np.abs(answer.rotation - np.array(GOLDEN["rotation"])).max() < GOLDEN["tolerance"]
    assert np.abs(answer.translation - np.array(GOLDEN["translation"])).max() < GOLDEN["tolerance"]
    assert answer.inliers.tolist() == GOLDEN["inliers"] and answer.source == GOLDEN["source"]
    t = answer.transformation
    assert t.shape == (4, 4) and np.array_equal(t[3], [0, 0, 0, 1])
    assert np.array_equal(t[:3, :3], answer.rotation) and np.array_equal(t[:3, 3], answer.translation)
    assert answer.inlier_probability.shape == (GOLDEN["n"],) and answer.logits is None


def test_matched_source_and_target_points_are_the_same_request(client):
    rows = np.array(GOLDEN["correspondences"], np.float32)
    o3d = pytest.importorskip("open3d")
    source = o3d.utility.Vector3dVector(rows[:, :3].astype(np.float64))
    pair = client.register(source, rows[:, 3:], return_logits=True)
    whole = client.register(rows)
    assert np.array_equal(pair.transformation, whole.transformation)
    assert pair.logits is not None and pair.logits.shape == (len(rows),)


def test_options_reach_the_server(client):
    rows = np.array(GOLDEN["correspondences"], np.float32)
    paper = client.register(rows, estimator="network", inlier_threshold=0.05)
    assert paper.source == "network"
    assert client.info()["default_model"] == GOLDEN["model"] and client.ready()


def test_refusals_raise_with_the_servers_error_type(client):
    rows = np.array(GOLDEN["correspondences"], np.float32)
    with pytest.raises(RegistrationError) as refused:
        client.register(rows, model="no-such-model")
    assert (refused.value.status, refused.value.error_type) == (404, "unknown_model")
    far = rows.copy()
    far[0, 0] = 1e6
    with pytest.raises(RegistrationError) as refused:
        client.register(far)
    assert (refused.value.status, refused.value.error_type) == (400, "invalid_input")
    with pytest.raises(ValueError):
        client.register(rows[:, :5])
