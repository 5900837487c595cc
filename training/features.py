"""FPFH features and FPFH-space correspondences, exactly as docs/design.md#data-protocol defines them.

Every source of pairs (the generator, the real-data loaders, evaluation on real scans) goes
through these functions, so synthetic and real pairs are preprocessed identically: voxel
grid, normals (radius 2v, 30 neighbours), FPFH (radius 5v, 100 neighbours), for each
sampled source point its nearest target point in FPFH space, inlier iff
|R x + t - y| < threshold. Per-cloud features are computed once (`CloudFeatures`) and
reused by every pair the cloud takes part in; a pair then costs only the feature search.
"""

from __future__ import annotations

import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

N_CORR = 2560
NATIVE_BINARY = Path(__file__).resolve().parent.parent / "target" / "release" / "detarnet"
OUTDOOR = {"voxel": 0.30, "inlier": 0.6}


@dataclass
class CloudFeatures:
    """A voxelised cloud with normals and FPFH; trees are built lazily and cached."""

    points: np.ndarray  # float32 [N,3]
    normals: np.ndarray  # float32 [N,3]
    fpfh: np.ndarray  # float32 [N,33]
    voxel: float
    _xyz_tree: cKDTree | None = field(default=None, init=False, repr=False)
    _fsq: np.ndarray | None = field(default=None, init=False, repr=False)

    def __len__(self) -> int:
        return len(self.points)

    @property
    def xyz_tree(self) -> cKDTree:
        if self._xyz_tree is None:
            self._xyz_tree = cKDTree(self.points)
        return self._xyz_tree

    @property
    def fpfh_sq(self) -> np.ndarray:
        if self._fsq is None:
            self._fsq = np.einsum("ij,ij->i", self.fpfh, self.fpfh)
        return self._fsq


def to_pcd(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))


def grid_order(pcd: o3d.geometry.PointCloud, points: np.ndarray, voxel: float) -> o3d.geometry.PointCloud:
    """The voxel centroids in the order of their voxels' integer coordinates (Open3D returns a
    hash map's order): the service's order (src/core/scan/voxel.rs), so that the same sampled
    indices pick the same points in both pipelines."""
    centroids = np.asarray(pcd.points)
    if len(centroids) == 0:
        return pcd
    origin = np.asarray(points, np.float64).min(axis=0) - 0.5 * voxel
    cells = np.floor((centroids - origin) / voxel).astype(np.int64)
    order = np.lexsort(cells.T[::-1])
    return to_pcd(centroids[order])


def compute_features(
    points: np.ndarray,
    voxel: float = 0.05,
    viewpoint: np.ndarray | None = (0.0, 0.0, 0.0),
    normal_radius: float | None = None,
    fpfh_radius: float | None = None,
) -> CloudFeatures:
    """Voxel grid (Open3D voxel_down_sample), normals, FPFH.

    viewpoint: where the sensor was, in the cloud's coordinates (normals are oriented towards
    it: the camera origin for a depth frame, the first camera for a fragment, the LiDAR for a
    scan); None orients them consistently with a tangent-plane propagation instead.
    """
    pcd = grid_order(to_pcd(points).voxel_down_sample(voxel), points, voxel)
    if len(pcd.points) == 0:  # e.g. a frame facing a wall closer than the depth cut
        z3, z33 = np.zeros((0, 3), np.float32), np.zeros((0, 33), np.float32)
        return CloudFeatures(z3, z3.copy(), z33, voxel)
    nr = 2 * voxel if normal_radius is None else normal_radius
    fr = 5 * voxel if fpfh_radius is None else fpfh_radius
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=nr, max_nn=30))
    if viewpoint is not None:
        pcd.orient_normals_towards_camera_location(np.asarray(viewpoint, np.float64))
    elif len(pcd.points) > 10:
        pcd.orient_normals_consistent_tangent_plane(10)
    f = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=fr, max_nn=100)
    )
    return CloudFeatures(
        np.asarray(pcd.points, np.float32),
        np.asarray(pcd.normals, np.float32),
        np.asarray(f.data, np.float32).T.copy(),
        voxel,
    )


def native_features(
    points: np.ndarray,
    voxel: float = 0.05,
    viewpoint: np.ndarray | None = (0.0, 0.0, 0.0),
    binary: Path | str | None = None,
) -> CloudFeatures:
    """`compute_features` by the service's own preprocessing (`detarnet features`, Rust): the
    same voxel grid, normals and FPFH as Open3D's (docs/design.md#scans-in), so data built with
    it is what serving computes. Radii are the protocol's 2 and 5 voxels."""
    binary = Path(binary) if binary is not None else NATIVE_BINARY
    vp = (0.0, 0.0, 0.0) if viewpoint is None else viewpoint
    with tempfile.TemporaryDirectory() as tmp:
        src, out = Path(tmp) / "cloud.npy", Path(tmp) / "features.npy"
        np.save(src, np.asarray(points, np.float64))
        cmd = [str(binary), "features", str(src), "--voxel", str(voxel), "-o", str(out),
               "--source-viewpoint", ",".join(str(float(v)) for v in vp)]  # fmt: skip
        subprocess.run(cmd, check=True, capture_output=True)
        rows = np.load(out)
    return CloudFeatures(rows[:, :3].copy(), rows[:, 3:6].copy(), rows[:, 6:].copy(), voxel)


def fpfh_nearest(query: np.ndarray, target: CloudFeatures, chunk: int = 1024) -> np.ndarray:
    """Index of the nearest target FPFH (Euclidean in 33-D) for each query descriptor.

    Brute force with BLAS: in 33-D it is faster than a k-d tree and gives the same answer
    (up to float32 rounding on exact ties)."""
    out = np.empty(len(query), dtype=np.int64)
    tf = target.fpfh
    tsq = target.fpfh_sq
    for i in range(0, len(query), chunk):
        q = query[i : i + chunk]
        d = tsq[None, :] - 2.0 * (q @ tf.T)
        out[i : i + chunk] = np.argmin(d, axis=1)
    return out


def sample_indices(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """k of n indices: without replacement when n >= k, else all of them plus repeats."""
    if n >= k:
        return np.sort(rng.choice(n, size=k, replace=False))
    extra = rng.choice(n, size=k - n, replace=True)
    return np.concatenate([np.arange(n), extra])


def overlap_ratio(
    src: CloudFeatures, tgt: CloudFeatures, rot: np.ndarray, trans: np.ndarray, radius: float
) -> float:
    """Fraction of source voxel points with a target point within `radius` after GT motion."""
    if len(src) == 0 or len(tgt) == 0:
        return 0.0
    x = src.points @ rot.T.astype(np.float32) + trans.astype(np.float32)
    d, _ = tgt.xyz_tree.query(x, k=1, distance_upper_bound=radius)
    return float(np.mean(np.isfinite(d)))


@dataclass
class Pair:
    """One training example in the shard contract's terms."""

    correspondences: np.ndarray  # float32 [n,6], source xyz then target xyz
    labels: np.ndarray  # uint8 [n]
    rotation: np.ndarray  # float32 [3,3]
    translation: np.ndarray  # float32 [3]
    inlier_ratio: float
    overlap: float
    kind: int  # 0 frame pair, 1 fragment pair


def make_pair(
    src: CloudFeatures,
    tgt: CloudFeatures,
    rot: np.ndarray,
    trans: np.ndarray,
    rng: np.random.Generator,
    n: int = N_CORR,
    inlier: float = 0.1,
    overlap_radius: float | None = None,
    kind: int = 0,
    overlap: float | None = None,
) -> Pair:
    """Putative correspondences src -> tgt (y ~ R x + t), labels, inlier ratio, overlap.

    The inlier ratio is the share of labelled inliers among the n sampled correspondences
    (what the network sees)."""
    idx = sample_indices(len(src), n, rng)
    nn = fpfh_nearest(src.fpfh[idx], tgt)
    x = src.points[idx]
    y = tgt.points[nn]
    rot = np.asarray(rot, np.float64)
    trans = np.asarray(trans, np.float64)
    res = np.linalg.norm(x @ rot.T + trans - y, axis=1)
    labels = (res < inlier).astype(np.uint8)
    if overlap is None:
        r = 2 * src.voxel if overlap_radius is None else overlap_radius
        overlap = overlap_ratio(src, tgt, rot, trans, r)
    return Pair(
        np.concatenate([x, y], axis=1).astype(np.float32),
        labels,
        rot.astype(np.float32),
        trans.astype(np.float32),
        float(labels.mean()),
        float(overlap),
        kind,
    )


def relative_pose(t_world_src: np.ndarray, t_world_tgt: np.ndarray) -> np.ndarray:
    """T_tgt<-src from two sensor-to-world poses."""
    return np.linalg.inv(t_world_tgt) @ t_world_src


def real_pair(
    src_points: np.ndarray,
    tgt_points: np.ndarray,
    t_tgt_src: np.ndarray,
    voxel: float = 0.05,
    inlier: float | None = None,
    n: int = N_CORR,
    seed: int = 0,
    src_viewpoint=(0.0, 0.0, 0.0),
    tgt_viewpoint=(0.0, 0.0, 0.0),
    kind: int = 0,
) -> Pair:
    """Turn a real scan pair (points in their own frames, y = T x) into correspondences.

    voxel: 0.05 indoor, 0.30 outdoor (or object scale, e.g. 0.003); inlier defaults to 2
    voxels (0.1 m indoor, 0.6 m outdoor). The same pipeline as the synthetic data."""
    inlier = 2 * voxel if inlier is None else inlier
    s = compute_features(src_points, voxel, src_viewpoint)
    t = compute_features(tgt_points, voxel, tgt_viewpoint)
    rng = np.random.default_rng(seed)
    return make_pair(s, t, t_tgt_src[:3, :3], t_tgt_src[:3, 3], rng, n, inlier, kind=kind)
