"""The client against the real release server on free loopback ports (bench/server.py starts it)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "clients" / "python"))
from detarnet_client import Client, CloudsRegistration, RegistrationError
from server import Server

GOLDEN = json.loads((ROOT / "model" / "golden" / "detarnet-indoor-small.json").read_text())


@pytest.fixture(scope="module")
def client():
    with Server(["--default-model", GOLDEN["model"]], log=Path("/tmp/detarnet-client-test.log")) as server:
        yield Client(f"http://127.0.0.1:{server.http}")


def test_the_golden_pair_comes_back_as_a_4x4_transformation(client):
    answer = client.register(np.array(GOLDEN["correspondences"], np.float32))
    assert answer.valid and answer.reason is None and answer.model["name"] == GOLDEN["model"]
    assert 0.0 < answer.confidence <= 1.0 and answer.explanation is None
    # Asking for more confidence than the answer has makes it invalid, with the reason in words.
    strict = client.register(np.array(GOLDEN["correspondences"], np.float32), min_confidence=1.0)
    assert strict.confidence == answer.confidence
    assert strict.valid == (answer.confidence >= 1.0)
    assert strict.valid or (strict.reason and strict.explanation)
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


def plane(corner, u, v, step=0.01) -> np.ndarray:
    """A rectangle from `corner` along the edges u and v, sampled every `step` metres."""
    u, v = np.asarray(u, np.float64), np.asarray(v, np.float64)
    a, b = (
        g.ravel()
        for g in np.meshgrid(
            np.arange(0, 1, step / np.linalg.norm(u)), np.arange(0, 1, step / np.linalg.norm(v))
        )
    )
    return np.asarray(corner) + np.outer(a, u) + np.outer(b, v)


def room(seed=0) -> np.ndarray:
    """A 1 m room around the sensor at the origin: floor, three walls and a box off centre (so
    that no symmetry maps it onto itself), 1 cm apart with 2 mm of noise: ~30k points."""
    x, y, z, floor = [1.0, 0, 0], [0, 1.0, 0], [0, 0, 0.6], -0.5
    faces = [
        plane([-0.5, -0.5, floor], x, y),
        plane([-0.5, 0.5, floor], x, z),
        plane([-0.5, -0.5, floor], y, z),
        plane([0.5, -0.5, floor], y, z),
    ]
    (bx, by), (w, d, h) = (0.1, 0.1), (0.3, 0.2, 0.2)
    faces += [
        plane([bx, by, floor + h], [w, 0, 0], [0, d, 0]),
        plane([bx, by, floor], [w, 0, 0], [0, 0, h]),
        plane([bx, by + d, floor], [w, 0, 0], [0, 0, h]),
        plane([bx, by, floor], [0, d, 0], [0, 0, h]),
        plane([bx + w, by, floor], [0, d, 0], [0, 0, h]),
    ]
    points = np.concatenate(faces)
    return points + np.random.default_rng(seed).normal(0, 0.002, points.shape)


def rotation(axis, degrees) -> np.ndarray:
    k = np.cross(np.eye(3), np.asarray(axis, np.float64) / np.linalg.norm(axis))
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


@pytest.fixture(scope="module")
def scans():
    """The room (source), a copy of it moved by 8 degrees and 0.2 m (target), and that motion."""
    truth = np.eye(4)
    truth[:3, :3] = rotation([0.3, -0.2, 1.0], 8.0)
    truth[:3, 3] = 0.2 * np.array([0.6, -0.4, 0.3]) / np.linalg.norm([0.6, -0.4, 0.3])
    source = room()
    return source, source @ truth[:3, :3].T + truth[:3, 3], truth


def assert_near(transformation, truth, degrees=3.0, metres=0.05):
    cos = (np.trace(transformation[:3, :3].T @ truth[:3, :3]) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < degrees
    assert np.linalg.norm(transformation[:3, 3] - truth[:3, 3]) < metres


def test_two_scans_register_to_the_known_motion(client, scans):
    source, target, truth = scans
    answer = client.register_clouds(source, target)
    assert isinstance(answer, CloudsRegistration) and answer.valid and answer.reason is None
    t = answer.transformation
    assert t.shape == (4, 4) and t.dtype == np.float64 and np.array_equal(t[3], [0, 0, 0, 1])
    assert np.array_equal(t[:3, :3], answer.rotation) and np.array_equal(t[:3, 3], answer.translation)
    assert_near(t, truth)
    assert 0 < answer.fitness <= 1 and answer.inlier_rmse >= 0
    info = answer.information
    assert info.shape == (6, 6) and np.allclose(info, info.T)
    assert answer.scans["source_points"] == len(source) and answer.scans["matching"] == "both"
    assert answer.correspondences is None and answer.logits is None
    assert "preprocessing" in answer.timing_ms


def test_a_cloud_with_points_is_the_same_request(client, scans):
    """An Open3D point cloud is anything with `.points`; float64 and float32 both go as float32."""
    source, target, truth = scans
    cloud = SimpleNamespace(points=source.astype(np.float32))
    answer = client.register_clouds(cloud, SimpleNamespace(points=target.tolist()))
    assert answer.valid
    assert_near(answer.transformation, truth)
    assert np.array_equal(answer.transformation, client.register_clouds(source, target).transformation)


def test_correspondences_come_back_when_asked(client, scans):
    source, target, _ = scans
    answer = client.register_clouds(source, target, return_correspondences=True)
    rows = answer.correspondences
    assert rows.shape == (answer.scans["correspondences"], 6) and rows.dtype == np.float64
    assert answer.inliers.max() < len(rows) and len(answer.inlier_probability) == len(rows)


def test_clouds_options_reach_the_server(client, scans):
    source, target, truth = scans
    answer = client.register_clouds(
        source,
        target,
        matching="sampled",
        refine_on_scans=False,
        voxel_size=0.05,
        source_viewpoint=[0, 0, 0],
        target_viewpoint=truth[:3, 3],  # the sensor, moved with the room
        estimator="consensus",
        inlier_threshold=0.1,
        model=GOLDEN["model"],
    )
    assert answer.scans["matching"] == "sampled" and answer.scans["refined_iterations"] is None
    assert answer.scans["correspondences"] == answer.scans["sampled"]
    assert answer.model["name"] == GOLDEN["model"]


def test_clouds_refusals_raise_with_the_servers_error_type(client, scans):
    source, target, _ = scans
    with pytest.raises(RegistrationError) as refused:
        client.register_clouds(source, target, voxel_size=100)
    assert (refused.value.status, refused.value.error_type) == (400, "invalid_input")
    assert "voxel_size" in refused.value.message
    with pytest.raises(RegistrationError) as refused:
        client.register_clouds(source, target, model="no-such-model")
    assert (refused.value.status, refused.value.error_type) == (404, "unknown_model")
    with pytest.raises(ValueError):
        client.register_clouds(source[:, :2], target)
