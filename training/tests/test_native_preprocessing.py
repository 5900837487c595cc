"""The service's native preprocessing (`detarnet features`, src/core/scan/) against Open3D's, on
a generated depth frame and on the real scans of ../shared/data when present.

The promise (docs/design.md#scans-in): the same voxel centroids, normals within 1 degree, FPFH
within a relative L2 difference of 1e-3 for 99% of the points (0.1 for all: the rest are
near-ties that a last-bit difference resolves the other way), and at least 99% of the FPFH
nearest-neighbour correspondences identical."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from training import depthcam, realscans, synth
from training import features as F

pytestmark = pytest.mark.skipif(
    not F.NATIVE_BINARY.exists(), reason="needs target/release/detarnet (cargo build --release)"
)


def generated_frames() -> tuple[np.ndarray, np.ndarray]:
    """Two depth frames of one generated room, ten frames apart, each in its camera's frame."""
    rng = np.random.default_rng(9001)
    scene = synth.make_scene(rng)
    poses = synth.make_trajectory(scene, rng, 12)
    sensor = depthcam.Sensor(depthcam.Camera(), rng)
    frames = [sensor.render(scene, poses[i])[0] for i in (0, 10)]
    return tuple(sensor.cam.backproject(d).astype(np.float64) for d in frames)


def compare(points: np.ndarray, voxel: float) -> tuple[F.CloudFeatures, np.ndarray]:
    """Checks one cloud; returns Open3D's features and the native FPFH in Open3D's order."""
    ref = F.compute_features(points, voxel)
    native = F.native_features(points, voxel)
    assert len(native) == len(ref), (len(native), len(ref))
    dist, order = cKDTree(native.points).query(ref.points)
    assert dist.max() < 1e-5, dist.max()  # the same centroids (float32 output)
    normals = native.normals[order].astype(np.float64)
    angle = np.degrees(np.arcsin(np.clip(np.linalg.norm(np.cross(ref.normals, normals), axis=1), 0, 1)))
    assert angle.max() < 1.0, angle.max()
    assert (np.einsum("ij,ij->i", ref.normals, normals) > 0).mean() > 0.999  # the same side
    fpfh = native.fpfh[order].astype(np.float64)
    ref_fpfh = ref.fpfh.astype(np.float64)
    rel = np.linalg.norm(fpfh - ref_fpfh, axis=1) / np.maximum(np.linalg.norm(ref_fpfh, axis=1), 1e-9)
    assert np.percentile(rel, 99) < 1e-3 and rel.max() < 0.1, (np.percentile(rel, 99), rel.max())
    return ref, fpfh


def nearest(query: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Exact FPFH nearest neighbours (the differences themselves, not the expanded form)."""
    return np.concatenate([
        np.argmin(((query[i : i + 256, None, :] - target[None]) ** 2).sum(-1), axis=1)
        for i in range(0, len(query), 256)
    ])  # fmt: skip


def check_pair(source: np.ndarray, target: np.ndarray, voxel: float) -> float:
    ref_s, nat_s = compare(source, voxel)
    ref_t, nat_t = compare(target, voxel)
    same = nearest(ref_s.fpfh.astype(np.float64), ref_t.fpfh.astype(np.float64)) == nearest(nat_s, nat_t)
    assert same.mean() >= 0.99, same.mean()
    return float(same.mean())


def test_a_generated_frame_pair_is_preprocessed_as_open3d_does():
    source, target = generated_frames()
    check_pair(source, target, 0.05)


def test_real_scans_are_preprocessed_as_open3d_does():
    if not realscans.shared_data_dir().exists():
        pytest.skip(f"{realscans.shared_data_dir()} is absent")
    _, source, target, _, _ = realscans.load_bunny_pairs()[0]
    check_pair(source.astype(np.float64), target.astype(np.float64), 0.003)
    source, target, _ = realscans.load_lidar_pair()
    check_pair(source.astype(np.float64), target.astype(np.float64), 0.3)
