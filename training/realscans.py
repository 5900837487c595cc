"""The project's small real scans (`../shared/data` beside the repository, when present): the
Stanford bunny pairs and an outdoor LiDAR pair, and how FPFH correspondences of them look
through the training pipeline."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from . import features as F
from .converters import read_pcd_points, read_ply_points


def shared_data_dir() -> Path:
    """The project's small real scans (`../shared/data` next to the repository)."""
    env = os.environ.get("DETARNET_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "shared" / "data"


def load_bunny_pairs(
    directory: Path | str | None = None, min_overlap: float = 0.3
) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, float]]:
    """Stanford bunny scan pairs: (name, src points, tgt points, T_tgt<-src, overlap)."""
    d = Path(directory) if directory else shared_data_dir() / "stanford_bunny"
    rows = [
        ln.split(",") for ln in (d / "pairs_gt.csv").read_text().splitlines()
        if ln and not ln.startswith("#") and not ln.startswith("src")
    ]  # fmt: skip
    scans: dict[str, np.ndarray] = {}
    out = []
    for r in rows:
        ov = min(float(r[2]), float(r[3]))
        if ov < min_overlap:
            continue
        for n in r[:2]:
            if n not in scans:
                scans[n] = read_ply_points(d / (n + ".gz"))
        t = np.array(r[4:20], dtype=np.float64).reshape(4, 4)
        out.append((f"{r[0]}->{r[1]}", scans[r[0]], scans[r[1]], t, ov))
    return out


def load_lidar_pair(directory: Path | str | None = None):
    """The shared outdoor LiDAR pair: (src points, tgt points, T_tgt<-src)."""
    d = Path(directory) if directory else shared_data_dir() / "lidar_pair"
    tgt = read_pcd_points(d / "251370668.pcd")
    src = read_pcd_points(d / "251371071.pcd")
    return src, tgt, np.loadtxt(d / "relative.txt").reshape(4, 4)


BUNNY = {"voxel": 0.003, "normal_radius": 0.01, "fpfh_radius": 0.025, "inlier": 0.01}


def real_scan_check(directory: Path | str | None = None, seed: int = 0) -> dict[str, list]:
    """FPFH inlier ratios of the shared real scans, through the same pipeline as training."""
    d = Path(directory) if directory else shared_data_dir()
    res: dict[str, list] = {"bunny": [], "lidar": []}
    if (d / "stanford_bunny").is_dir():
        # A scan is in several pairs (the same array each time): its features are computed once.
        cache: dict[int, F.CloudFeatures] = {}
        for name, s, t, tr, ov in load_bunny_pairs(d / "stanford_bunny", 0.0):
            for p in (s, t):
                if id(p) not in cache:
                    cache[id(p)] = F.compute_features(
                        p, BUNNY["voxel"], (0.0, 0.0, 1.0), BUNNY["normal_radius"], BUNNY["fpfh_radius"]
                    )
            fs = [cache[id(s)], cache[id(t)]]
            p = F.make_pair(fs[0], fs[1], tr[:3, :3], tr[:3, 3], np.random.default_rng(seed),
                            inlier=BUNNY["inlier"], overlap_radius=2 * BUNNY["voxel"])  # fmt: skip
            res["bunny"].append((name, ov, p.inlier_ratio, p.overlap))
    if (d / "lidar_pair").is_dir():
        s, t, tr = load_lidar_pair(d / "lidar_pair")
        p = F.real_pair(s, t, tr, voxel=F.OUTDOOR["voxel"], inlier=F.OUTDOOR["inlier"], seed=seed)
        res["lidar"].append(("251371071->251370668", None, p.inlier_ratio, p.overlap))
    return res
