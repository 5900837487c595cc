"""Data pipeline tests: deterministic generation, the shard contract, labels vs ground truth,
real-format loaders, and (when ../shared/data is present) the pipeline on real scans."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from training import converters as C
from training import datasets as D
from training import depthcam as Dc
from training import features as F
from training import generate as G
from training import realscans as R
from training import synth as S
from training.meshes import random_rotation

TINY = G.GenConfig(
    pairs_per_shard=8,
    n_frames=72,
    render_every=3,
    fragment_frames=(24, 24),
    fragment_stride=12,
    image_scale=0.25,
    min_points=50,
)


@pytest.fixture(scope="module")
def tiny_shard():
    return G.generate_shard(7, 0, TINY)


def _check_contract(a: dict, n: int = F.N_CORR) -> None:
    D.check_shard(a)
    for k, dt in D.FIELDS.items():
        assert a[k].dtype == dt, k
    assert a["correspondences"].shape[1:] == (n, 6)
    assert set(np.unique(a["kind"])) <= {0, 1}
    assert set(np.unique(a["labels"])) <= {0, 1}
    r = a["rotation"].astype(np.float64)
    assert np.allclose(r @ r.transpose(0, 2, 1), np.eye(3), atol=1e-4)
    assert np.allclose(np.linalg.det(r), 1.0, atol=1e-4)


def _check_labels(a: dict, thr: float) -> None:
    x, y = a["correspondences"][..., :3], a["correspondences"][..., 3:]
    r, t = a["rotation"].astype(np.float64), a["translation"].astype(np.float64)
    res = np.linalg.norm(np.einsum("pij,pnj->pni", r, x) + t[:, None] - y, axis=-1)
    far = np.abs(res - thr) > 1e-4  # ignore float32 ties on the threshold
    assert np.array_equal((res < thr)[far], a["labels"].astype(bool)[far])
    assert np.allclose(a["labels"].mean(axis=1), a["inlier_ratio"], atol=1e-6)


def write_log(path: Path | str, entries: list[tuple[int, int, np.ndarray]], n: int) -> None:
    """A 3DMatch `gt.log`, as converters.read_log reads it."""
    lines = []
    for i, j, t in entries:
        lines.append(f"{i}\t{j}\t{n}")
        lines += ["\t".join(f"{v:.8e}" for v in row) for row in np.asarray(t)]
    Path(path).write_text("\n".join(lines) + "\n")


def test_generation_deterministic_and_contract(tiny_shard):
    a = tiny_shard
    b = G.generate_shard(7, 0, TINY)
    for k in D.FIELDS:
        assert np.array_equal(a[k], b[k]), k
    _check_contract(a)
    _check_labels(a, TINY.inlier)
    assert len(a["kind"]) == TINY.pairs_per_shard
    assert (a["overlap"] >= 0).all() and (a["overlap"] <= 1).all()
    assert a["inlier_ratio"].max() > 0  # some signal even at a quarter resolution
    c = G.generate_shard(8, 0, TINY)
    assert not np.array_equal(a["correspondences"], c["correspondences"])


@pytest.mark.skipif(not F.NATIVE_BINARY.exists(), reason="needs target/release/detarnet")
def test_native_preprocessing_makes_the_same_shard(tiny_shard):
    """`"preprocessing": "native"` (the service's own code) gives the Open3D shard: the same
    pairs, the same labels up to the few correspondences an FPFH near-tie sends elsewhere."""
    native = G.generate_shard(7, 0, replace(TINY, preprocessing="native"))
    _check_contract(native)
    _check_labels(native, TINY.inlier)
    for k in ("rotation", "translation", "kind"):
        assert np.array_equal(native[k], tiny_shard[k]), k
    same = np.isclose(native["correspondences"], tiny_shard["correspondences"], atol=1e-5).all(-1)
    assert same.mean() >= 0.99, same.mean()


def test_shard_roundtrip_and_resume(tmp_path, tiny_shard):
    p = D.write_shard(D.shard_path(tmp_path, 0), tiny_shard)
    back = D.read_shard(p)
    for k in D.FIELDS:
        assert np.array_equal(back[k], tiny_shard[k])
    ds = D.ShardDataset(tmp_path)
    assert len(ds) == TINY.pairs_per_shard
    assert ds[3]["correspondences"].shape == (F.N_CORR, 6)
    assert sum(1 for _ in ds.iter_shuffled()) == len(ds)
    # the CLI skips shards that exist and fills in the missing ones
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({k: v for k, v in asdict(TINY).items() if k != "pairs_per_shard"}))
    args = ["--set", "s", "--out-root", str(tmp_path / "root"), "--seed", "7", "--pairs", "16"]
    args += ["--pairs-per-shard", "8", "--config", str(cfg)]
    d = tmp_path / "root" / "s"
    D.write_shard(D.shard_path(d, 0), tiny_shard)
    mtime = D.shard_path(d, 0).stat().st_mtime_ns
    assert G.main(args) == 0
    assert D.shard_path(d, 0).stat().st_mtime_ns == mtime
    assert len(D.list_shards(d)) == 2
    assert not list(d.glob(".*tmp*"))


def test_voxel_average_and_fuse():
    pts = np.array([[0.001, 0, 0], [0.004, 0, 0], [0.5, 0, 0]], np.float32)
    mean, cnt = Dc.voxel_average(pts, 0.01)
    assert len(mean) == 2 and sorted(cnt.tolist()) == [1, 2]
    pose = np.eye(4)
    pose[:3, 3] = [1, 2, 3]
    fused = Dc.fuse([pts, pts[:2] - [1, 2, 3]], [np.eye(4), pose], voxel=0.01, min_count=2)
    assert len(fused) == 1  # the far point is seen once: dropped
    assert np.allclose(fused[0], [0.0025, 0, 0], atol=1e-6)


def _room_cloud(seed: int = 0, n: int = 300000, half: float = 1.2) -> np.ndarray:
    """A dense cloud sampled (area-weighted, seeded) from a synthetic room's meshes, cropped
    to a 2*half wide column around the room centre."""
    rng = np.random.default_rng(seed)
    scene = S.make_scene(rng)
    tri = np.concatenate([v[f] for v, f, _ in scene.objects])  # [T,3,3]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    k = rng.choice(len(tri), size=n, p=area / area.sum())
    a, b = rng.random((2, n, 1))
    flip = a + b > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    t = tri[k]
    p = t[:, 0] + a * (t[:, 1] - t[:, 0]) + b * (t[:, 2] - t[:, 0])
    c = np.array(scene.size[:2]) / 2
    keep = (np.abs(p[:, :2] - c) < half).all(axis=1)
    return p[keep].astype(np.float32)


def _rigid(rng, max_angle=0.5, max_t=0.5) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = random_rotation(rng, max_angle)
    t[:3, 3] = rng.uniform(-max_t, max_t, 3)
    return t


def test_features_identity_pair():
    pts = _room_cloud(1)
    f = F.compute_features(pts, 0.05, viewpoint=pts.mean(0))
    assert f.fpfh.shape == (len(f), 33)
    p = F.make_pair(f, f, np.eye(3), np.zeros(3), np.random.default_rng(0))
    assert p.overlap == pytest.approx(1.0)
    assert p.inlier_ratio > 0.9


def test_empty_cloud_features():
    f = F.compute_features(np.zeros((0, 3), np.float32), 0.05)
    assert len(f) == 0 and f.fpfh.shape == (0, 33)
    one = F.compute_features(np.zeros((1, 3), np.float32), 0.05)
    assert one.fpfh.shape == (1, 33)


def test_3dmatch_loader_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    pts = _room_cloud(2)
    t = _rigid(rng)  # maps cloud_bin_1 into cloud_bin_0
    scene = tmp_path / "3dm" / "kitchen"
    scene.mkdir(parents=True)
    o3d.io.write_point_cloud(str(scene / "cloud_bin_0.ply"), F.to_pcd(pts))
    inv = np.linalg.inv(t)
    o3d.io.write_point_cloud(str(scene / "cloud_bin_1.ply"), F.to_pcd(pts @ inv[:3, :3].T + inv[:3, 3]))
    write_log(scene / "gt.log", [(0, 1, t)], 2)
    assert C.read_log(scene / "gt.log")[0][:2] == (0, 1)
    n = C.convert_3dmatch(tmp_path / "3dm", tmp_path / "out", per_shard=4)
    assert n == 1
    a = D.read_shard(D.shard_path(tmp_path / "out", 0))
    _check_contract(a)
    _check_labels(a, 0.1)
    assert np.allclose(a["rotation"][0], t[:3, :3], atol=1e-5)
    assert a["kind"][0] == 1 and a["inlier_ratio"][0] > 0.1


def test_frames_loader_roundtrip(tmp_path):
    rng = np.random.default_rng(3)
    scene = S.make_scene(rng)
    poses = S.make_trajectory(scene, rng, 40)
    cam = Dc.Camera(width=160, height=120, fx=146.25, fy=146.25, cx=80, cy=60)
    sensor = Dc.Sensor(cam, rng, noise=0.5)
    seq = tmp_path / "frames" / "seq-01"
    seq.mkdir(parents=True)
    np.savetxt(seq.parent / "camera-intrinsics.txt", [[146.25, 0, 80], [0, 146.25, 60], [0, 0, 1]])
    for k in range(0, 40, 10):
        depth, _ = sensor.render(scene, poses[k])
        mm = np.round(depth * 1000).astype(np.uint16)
        o3d.io.write_image(str(seq / f"frame-{k:06d}.depth.png"), o3d.geometry.Image(mm))
        np.savetxt(seq / f"frame-{k:06d}.pose.txt", poses[k])
    assert len(C.find_frame_sequences(tmp_path / "frames")[seq]) == 4
    n = C.convert_frames(
        tmp_path / "frames", tmp_path / "out", n_pairs=3, per_shard=8, gap=(1, 2), min_overlap=0.1
    )
    assert n >= 1
    a = D.read_shard(D.shard_path(tmp_path / "out", 0))
    _check_contract(a)
    _check_labels(a, 0.1)
    assert (a["kind"] == 0).all()
    assert a["inlier_ratio"].max() > 0


def test_kitti_loader_roundtrip(tmp_path):
    world = _room_cloud(4, n=150000, half=3.0).astype(np.float64) * 5.0  # ~30 m across
    seq = tmp_path / "kitti" / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    (tmp_path / "kitti" / "poses").mkdir()
    (seq / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    rng = np.random.default_rng(0)
    poses, c = [], world.mean(0)
    for k in range(3):
        t = _rigid(rng, max_angle=0.1, max_t=0.0)
        t[:3, 3] = c + [6.0 * k - 6.0, 0.5 * k, 0.0]
        poses.append(t)
        inv = np.linalg.inv(t)
        scan = world @ inv[:3, :3].T + inv[:3, 3]
        scan = scan[np.linalg.norm(scan[:, :2], axis=1) < 12.0]
        np.column_stack([scan, np.ones(len(scan))]).astype(np.float32).tofile(
            seq / "velodyne" / f"{k:06d}.bin"
        )
    np.savetxt(tmp_path / "kitti" / "poses" / "00.txt", np.array([p[:3].ravel() for p in poses]))
    n = C.convert_kitti(tmp_path / "kitti", tmp_path / "out", min_dist=10.0)
    assert n == 1  # scans 0 and 2 are 12 m apart
    a = D.read_shard(D.shard_path(tmp_path / "out", 0))
    _check_contract(a)
    _check_labels(a, 0.6)
    gt = np.linalg.inv(poses[2]) @ poses[0]
    assert np.allclose(a["rotation"][0], gt[:3, :3], atol=2e-3)
    assert np.allclose(a["translation"][0], gt[:3, 3], atol=0.05)


def test_pcd_and_ply_readers(tmp_path):
    pts = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    o3d.io.write_point_cloud(str(tmp_path / "a.pcd"), F.to_pcd(pts), write_ascii=False)
    assert np.allclose(C.read_pcd_points(tmp_path / "a.pcd"), pts, atol=1e-6)
    o3d.io.write_point_cloud(str(tmp_path / "a.ply"), F.to_pcd(pts), write_ascii=True)
    assert np.allclose(C.read_ply_points(tmp_path / "a.ply"), pts, atol=1e-5)


SHARED = R.shared_data_dir()


@pytest.mark.skipif(not (SHARED / "lidar_pair").is_dir(), reason=f"{SHARED} absent")
def test_real_lidar_pair():
    s, t, tr = R.load_lidar_pair()
    p = F.real_pair(s, t, tr, voxel=0.3, inlier=0.6)
    assert p.correspondences.shape == (F.N_CORR, 6)
    assert p.overlap > 0.6
    assert p.inlier_ratio > 0.15  # measured 0.285


@pytest.mark.skipif(not (SHARED / "stanford_bunny").is_dir(), reason=f"{SHARED} absent")
def test_real_bunny_pair():
    name, s, t, tr, _ = R.load_bunny_pairs(min_overlap=0.85)[0]
    b = R.BUNNY
    fs = F.compute_features(s, b["voxel"], (0, 0, 1), b["normal_radius"], b["fpfh_radius"])
    ft = F.compute_features(t, b["voxel"], (0, 0, 1), b["normal_radius"], b["fpfh_radius"])
    p = F.make_pair(fs, ft, tr[:3, :3], tr[:3, 3], np.random.default_rng(0), inlier=b["inlier"])
    assert p.inlier_ratio > 0.3, name  # bun000 -> bun045 measured 0.53
