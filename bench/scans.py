"""Scans in (BENCHMARKS.md, "Scans in"), three measurements:

1. the preprocessing of one Kinect-class depth frame (`criterion/data/frame-a.png`), stage by
   stage, by the service's code (`detarnet features`, its own stage times) and by Open3D 0.20
   on the same points, on 1 and on 2 threads each (Open3D's OpenMP threads set per process);
2. one cloud of `--big` points (a generated room tiled to that size) through `detarnet
   features`: wall time and peak RSS;
3. `POST /register/clouds` at concurrency 1 and 8 with two clouds of `--points` points each
   (the Python client, multipart NPY, in `load.run_point`'s closed loop): latency percentiles,
   the server's stage means and its peak RSS.

    python bench/scans.py [--rounds 5] [--big 1000000] [--points 100000] [--duration 5]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from load import run_point
from server import BIN, ROOT, Server, server_means_ms, stage_totals

sys.path.insert(0, str(ROOT / "clients" / "python"))
from detarnet_client import Client, RegistrationError

FRAMES = ROOT / "criterion" / "data"
OPEN3D = """
import json, sys, time
import numpy as np, open3d as o3d
pts, voxel, rounds = np.load(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
times = {"voxel": [], "normals": [], "fpfh": []}
for _ in range(rounds):
    t0 = time.perf_counter()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(voxel)
    t1 = time.perf_counter()
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    pcd.orient_normals_towards_camera_location(np.zeros(3))
    t2 = time.perf_counter()
    o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
    t3 = time.perf_counter()
    for k, v in zip(times, (t1 - t0, t2 - t1, t3 - t2)):
        times[k].append(1e3 * v)
print(json.dumps({k: sorted(v)[len(v) // 2] for k, v in times.items()}))
"""


def frame_points() -> np.ndarray:
    from PIL import Image

    meta = json.loads((FRAMES / "frames.json").read_text())
    fx, fy, cx, cy = meta["intrinsics"]
    depth = np.asarray(Image.open(FRAMES / "frame-a.png"), np.float64) / meta["depth_scale"]
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    return np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=1)


def native_stages(cloud: Path, voxel: float, threads: int, rounds: int) -> dict:
    """Median stage times of `detarnet features` (its own in-process timings)."""
    found = {"voxel": [], "normals": [], "fpfh": []}
    pattern = r"voxel grid ([\d.]+) ms, normals ([\d.]+) ms, fpfh ([\d.]+) ms"
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(rounds):
            cmd = [str(BIN), "features", str(cloud), "--voxel", str(voxel), "--threads", str(threads),
                   "-o", f"{tmp}/f.npy"]  # fmt: skip
            err = subprocess.run(cmd, check=True, capture_output=True, text=True).stderr
            for key, value in zip(found, re.search(pattern, err).groups(), strict=True):
                found[key].append(float(value))
    return {k: statistics.median(v) for k, v in found.items()}


def open3d_stages(cloud: Path, voxel: float, threads: int, rounds: int) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    out = subprocess.run([sys.executable, "-c", OPEN3D, str(cloud), str(voxel), str(rounds)],
                         check=True, capture_output=True, text=True, env=env)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def preprocessing(rounds: int) -> dict:
    points = frame_points()
    out = {"points": len(points)}
    with tempfile.TemporaryDirectory() as tmp:
        cloud = Path(tmp) / "frame.npy"
        np.save(cloud, points)
        for threads in (1, 2):
            out[f"detarnet-{threads}"] = native_stages(cloud, 0.05, threads, rounds)
            out[f"open3d-{threads}"] = open3d_stages(cloud, 0.05, threads, rounds)
    return out


def tiled(points: np.ndarray, n: int) -> np.ndarray:
    """`n` points: copies of `points` side by side (5 m apart), a room-sized scene per copy."""
    copies = -(-n // len(points))
    shifts = np.arange(copies)[:, None] * np.array([5.0, 0.0, 0.0])
    return (points[None] + shifts[:, None]).reshape(-1, 3)[:n]


def big_cloud(n: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cloud = Path(tmp) / "big.npy"
        np.save(cloud, tiled(frame_points(), n).astype(np.float32))
        cmd = [str(BIN), "features", str(cloud), "--threads", "2", "-o", f"{tmp}/f.npy"]
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
        err = proc.stderr.read()
        _, status, usage = os.wait4(proc.pid, 0)  # this child's own peak RSS, in KiB
        wall = time.perf_counter() - start
        if status != 0:
            raise RuntimeError(err)
        peak = usage.ru_maxrss
    return {"points": n, "seconds": round(wall, 2), "peak_rss_mib": round(peak / 1024, 1),
            "log": err.strip()}  # fmt: skip


def clouds_caller(client: Client, source: np.ndarray, target: np.ndarray):
    """One `/register/clouds` request as `load.run_point` calls it: (outcome, ms, retry_after)."""

    def call() -> tuple[str, float, float | None]:
        t0 = time.perf_counter()
        try:
            client.register_clouds(source, target)
            outcome, retry = "ok", None
        except RegistrationError as e:
            outcome, retry = ("shed", e.retry_after) if e.status == 503 else ("error", None)
        return outcome, 1e3 * (time.perf_counter() - t0), retry

    return call


def load(points: int, duration: float) -> dict:
    cloud = tiled(frame_points(), points)
    rng = np.random.default_rng(0)
    target = cloud[rng.permutation(len(cloud))] + rng.normal(0, 0.002, cloud.shape)
    out = {"points_per_cloud": points}
    with Server(["--max-in-flight", "16"]) as server:
        client = Client(f"http://127.0.0.1:{server.http}", timeout=120)
        for concurrency in (1, 8):
            before = stage_totals(server.http)
            point = run_point(
                lambda: clouds_caller(client, cloud, target), concurrency, duration, None, server.pid
            )
            point["server_ms"] = server_means_ms(before, stage_totals(server.http))
            out[f"c{concurrency}"] = point
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--big", type=int, default=1_000_000)
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--duration", type=float, default=5.0, help="seconds per concurrency")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "scans.json")
    args = ap.parse_args()
    result = {
        "preprocessing_ms": preprocessing(args.rounds),
        "big_cloud": big_cloud(args.big),
        "load": load(args.points, args.duration),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
