"""The outdoor generator (training/lidar.py, generate.street_pairs): the scan's shape and beam
geometry, the range cut, the pairs' protocol, determinism per seed."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest

from training import generate as G
from training import lidar as L

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "data-outdoor.json"


@pytest.fixture(scope="module")
def street():
    rng = np.random.default_rng([7, 0])
    s = L.make_street(rng, 80.0)
    return s, L.make_drive(s, rng, (8.0, 10.0))


def outdoor_config(**over) -> G.GenConfig:
    cfg = G.GenConfig(**{**asdict(G.GenConfig()), **json.loads(CONFIG.read_text())})
    return replace(cfg, **over)


def test_the_sensor_has_the_hdl64_geometry():
    lidar = L.Lidar()
    elev = lidar.elevations_deg
    assert len(elev) == 64
    assert elev.max() == pytest.approx(2.0) and elev.min() == pytest.approx(-24.8)
    assert np.all(np.diff(elev) < 0)
    assert lidar.columns == 4000  # 0.09 degrees of azimuth


def test_a_scan_lies_on_the_beams_within_range(street):
    s, drive = street
    lidar = L.Lidar(motion_distortion=0.0, range_sigma=0.0, elevation_jitter_deg=0.0)
    pts = L.scan(s, drive, 2.0, lidar, np.random.default_rng(1))
    assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 3
    # most of the 256000 rays return: the ground, facades, cars (the sky does not)
    assert 0.3 * 64 * 4000 < len(pts) < 64 * 4000
    r = np.linalg.norm(pts, axis=1)
    assert r.min() > lidar.range_min and r.max() < lidar.range_fade[1]
    # without noise every return lies on one of the 64 beams
    elev = np.degrees(np.arcsin(pts[:, 2] / r))
    nearest = np.abs(elev[:, None] - lidar.elevations_deg[None]).min(1)
    assert np.percentile(nearest, 99.9) < 1e-3
    # the ground is there: the lowest beam meets it about 1.73 m / tan(24.8 deg) = 3.8 m away
    low = pts[np.abs(elev - lidar.elevations_deg[-1]) < 0.01]
    assert np.median(np.linalg.norm(low[:, :2], axis=1)) == pytest.approx(3.75, abs=1.0)


def test_returns_beyond_the_range_are_lost(street):
    s, drive = street
    lidar = L.Lidar(range_fade=(20.0, 30.0))
    pts = L.scan(s, drive, 2.0, lidar, np.random.default_rng(1))
    assert np.linalg.norm(pts, axis=1).max() < 30.0 + 4 * lidar.range_sigma


def test_a_scan_is_the_same_for_the_same_seed(street):
    s, drive = street
    a = L.scan(s, drive, 3.0, L.Lidar(), np.random.default_rng(5))
    b = L.scan(s, drive, 3.0, L.Lidar(), np.random.default_rng(5))
    c = L.scan(s, drive, 3.0, L.Lidar(), np.random.default_rng(6))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_the_drive_keeps_to_the_street_at_urban_speed(street):
    s, drive = street
    poses = drive.poses(np.arange(0.0, drive.times[-1], 0.1))
    speed = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) / 0.1
    assert 2.0 < np.median(speed) < 13.0
    # within the road, the sensor at its height above the ground
    assert np.abs(drive.d).max() < s.road_half
    ground = s.ground.height(poses[:, 0, 3], poses[:, 1, 3])
    assert np.allclose(poses[:, 2, 3] - ground, 1.73, atol=0.1)
    assert np.allclose(np.einsum("nij,nik->njk", poses[:, :3, :3], poses[:, :3, :3]), np.eye(3), atol=1e-9)


def test_street_pairs_follow_the_protocol_and_repeat_per_seed():
    cfg = outdoor_config(pairs_per_shard=8, street_length=(70.0, 70.0), odometry_fraction=0.25)
    pairs = list(G.scene_pairs(3, 0, cfg))
    assert len(pairs) == 8
    moved = np.array([np.linalg.norm(p.transform[:3, 3]) for p in pairs])
    odometry = np.array([p.gap == 1 for p in pairs])
    assert odometry.sum() == 2
    assert np.all(moved[~odometry] >= cfg.pair_distance[0])
    assert np.all(moved[odometry] < 2.0)
    for p in pairs:
        x, y = p.pair.correspondences[:, :3], p.pair.correspondences[:, 3:]
        res = np.linalg.norm(x @ p.pair.rotation.T + p.pair.translation - y, axis=1)
        assert np.array_equal(p.pair.labels, (res < 0.6).astype(np.uint8))
        assert p.pair.overlap >= cfg.frame_min_overlap
    again = list(G.scene_pairs(3, 0, cfg))
    assert all(
        np.array_equal(a.pair.correspondences, b.pair.correspondences)
        for a, b in zip(pairs, again, strict=True)
    )
