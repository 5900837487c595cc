"""Generate training shards: synthetic rooms by default, or real data in standard formats.

    python -m training.generate --set train --seed 0 --pairs 20000 --workers 2
    python -m training.generate --set val --seed 1000 --pairs 512
    python -m training.generate --set 3dm --from-3dmatch DIR     (also --from-frames, --from-kitti)
    python -m training.generate --set train --stats

Each shard is one room and one hand-held trajectory, generated from (seed, shard index)
alone, so runs are deterministic, resumable (existing shards are skipped) and parallel.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one core per worker; the other core trains

import argparse
import itertools
import json
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from . import converters, realscans
from . import datasets as D
from . import depthcam as Dc
from . import features as F
from . import lidar as Ld
from . import synth as S
from .meshes import axis_angle


@dataclass
class GenConfig:
    """Knobs of the synthetic generator (DATA.md explains each)."""

    pairs_per_shard: int = 256
    fragment_fraction: float = 0.35  # share of fragment pairs per shard
    n_frames: int = 420  # trajectory length at 30 Hz
    speed: tuple[float, float] = (0.006, 0.02)  # camera path, metres per 30 Hz frame (per sequence)
    render_every: int = 3  # frames rendered (10 Hz); gaps and fragment windows in 30 Hz frames
    frame_gap: tuple[int, int] = (10, 100)
    frame_min_overlap: float = 0.3
    fragment_frames: tuple[int, int] = (40, 60)  # frames fused into one fragment (3DMatch: 50)
    fragment_stride: int = 15
    fragment_min_overlap: float = 0.15
    fusion_voxel: float = 0.02
    # fusion uses drifting poses (random walk per fused frame), like a real reconstruction's
    drift_t: float = 0.004  # metres per fused frame
    drift_r: float = 0.15  # degrees per fused frame
    # pairs above these overlaps are kept only with the given probability (real benchmarks
    # are dominated by partial overlap; very easy near-duplicate pairs teach little)
    frame_easy: tuple[float, float] = (0.8, 0.4)
    fragment_easy: tuple[float, float] = (0.5, 0.3)
    voxel: float = 0.05
    # "open3d" (training/features.py) or "native": the service's own preprocessing, run by
    # `detarnet features` (docs/design.md#scans-in), so the data is what serving computes
    preprocessing: str = "open3d"
    inlier: float = 0.1
    noise: tuple[float, float] = (0.5, 1.0)  # sensor noise scale per sequence
    clutter: tuple[float, float] = (0.8, 1.6)
    min_points: int = 400  # frames / fragments with fewer voxels are not used
    image_scale: float = 1.0  # < 1 renders a smaller image (tests); intrinsics scale with it
    look_at_objects: float = 0.7  # share of trajectory targets on furniture (vs anywhere)
    # "room" (indoor rooms, a hand-held depth camera) or "street" (street scenes, a car's 64-beam
    # LiDAR; the knobs below, with voxel 0.3 and inlier 0.6 in configs/data-outdoor.json)
    scene: str = "room"
    street_length: tuple[float, float] = (150.0, 250.0)  # metres of street per shard
    drive_speed: tuple[float, float] = (5.0, 14.0)  # m/s (18-50 km/h), per sequence
    scan_spacing: tuple[float, float] = (2.0, 3.0)  # metres driven between scanned frames
    pair_distance: tuple[float, float] = (10.0, 14.0)  # a pair's second scan: the first this far on
    odometry_fraction: float = 0.25  # share of pairs that are consecutive 10 Hz frames
    motion_distortion: float = 0.25  # share of the sweep's motion left in a scan (Lidar)


def _frame_points(depth: np.ndarray, cam: Dc.Camera) -> np.ndarray:
    return cam.backproject(depth)


def _drift(poses: np.ndarray, frames: list[int], rng, cfg: GenConfig) -> list[np.ndarray]:
    """Poses of the fused frames with accumulated odometry-like error (first one exact)."""
    out, err = [], np.eye(4)
    for k, f in enumerate(frames):
        if k > 0:
            step = np.eye(4)
            ang = np.deg2rad(rng.normal(0, cfg.drift_r))
            step[:3, :3] = axis_angle(rng.normal(size=3), ang)
            step[:3, 3] = rng.normal(0, cfg.drift_t, 3)
            err = err @ step
        out.append(poses[f] @ err)
    return out


def _accepted_pair(src, tgt, pose_src, pose_tgt, min_overlap, easy, kind, cfg, rng):
    """The pair src -> tgt, or None when its overlap is below `min_overlap` or it is an easy
    pair (overlap above easy[0]) dropped by the thinning that keeps only a share easy[1]."""
    t = F.relative_pose(pose_src, pose_tgt)
    ov = F.overlap_ratio(src, tgt, t[:3, :3], t[:3, 3], 2 * cfg.voxel)
    if ov < min_overlap:
        return None
    if ov > easy[0] and rng.random() > easy[1]:
        return None
    return F.make_pair(src, tgt, t[:3, :3], t[:3, 3], rng, inlier=cfg.inlier, kind=kind, overlap=ov)


@dataclass
class ScenePair:
    """One accepted pair and where it came from. `generate_shard` keeps only `pair` (the
    correspondences); scanpairs.py saves the clouds too, to test registration on raw scans."""

    pair: F.Pair
    kind: int  # 0 frame pair, 1 fragment pair
    gap: int  # 30 Hz frames between the two frames / fragment starts
    transform: np.ndarray  # float64 4x4, target <- source
    source: np.ndarray | None = None  # raw frame points or fused fragment (keep_clouds only)
    target: np.ndarray | None = None


def _features(points: np.ndarray, cfg: GenConfig) -> F.CloudFeatures:
    """A cloud in its (first) camera's frame, preprocessed as `cfg.preprocessing` says."""
    if cfg.preprocessing == "native":
        return F.native_features(points, cfg.voxel, viewpoint=(0.0, 0.0, 0.0))
    if cfg.preprocessing != "open3d":
        raise ValueError(f"preprocessing must be 'open3d' or 'native', got {cfg.preprocessing!r}")
    return F.compute_features(points, cfg.voxel, viewpoint=(0.0, 0.0, 0.0))


def scene_pairs(seed: int, index: int, cfg: GenConfig, keep_clouds: bool = False) -> Iterator[ScenePair]:
    """The accepted pairs of scene (seed, index), in shard order: a room, a trajectory,
    fragment pairs, then frame pairs, up to cfg.pairs_per_shard in all.

    A generator shared by `generate_shard` and scanpairs.py so both draw the very same
    random stream (the shards stay bit-identical); `keep_clouds` also holds every frame's
    raw points and every fragment's fused cloud, which training never needs."""
    if cfg.scene == "street":
        yield from street_pairs(seed, index, cfg, keep_clouds)
        return
    if cfg.scene != "room":
        raise ValueError(f"scene must be 'room' or 'street', got {cfg.scene!r}")
    rng = np.random.default_rng([seed, index])
    scene = S.make_scene(rng, clutter=rng.uniform(*cfg.clutter))
    poses = S.make_trajectory(
        scene, rng, cfg.n_frames, speed=tuple(cfg.speed), look_at_objects=cfg.look_at_objects
    )
    k = cfg.image_scale
    cam = Dc.Camera(width=round(640 * k), height=round(480 * k), fx=585.0 * k, fy=585.0 * k,
                    cx=320.0 * k, cy=240.0 * k)  # fmt: skip
    sensor = Dc.Sensor(cam, rng, noise=rng.uniform(*cfg.noise))
    frames = np.arange(0, cfg.n_frames, cfg.render_every)
    feats: dict[int, F.CloudFeatures] = {}
    fine: dict[int, np.ndarray] = {}
    raw: dict[int, np.ndarray] = {}
    for f in frames:
        depth, _ = sensor.render(scene, poses[f])
        pts = _frame_points(depth, cam)
        if keep_clouds:
            raw[int(f)] = pts
        fine[int(f)], _ = Dc.voxel_average(pts, cfg.fusion_voxel)
        feats[int(f)] = _features(pts, cfg)
    good = [f for f in feats if len(feats[f]) >= cfg.min_points]

    n_frag = round(cfg.pairs_per_shard * cfg.fragment_fraction)
    n = 0

    # fragment pairs: sliding windows fused in their first frame's coordinates
    win = int(rng.integers(cfg.fragment_frames[0], cfg.fragment_frames[1] + 1))
    starts = list(range(0, cfg.n_frames - win + 1, cfg.fragment_stride))
    frags: dict[int, F.CloudFeatures] = {}
    clouds: dict[int, np.ndarray] = {}
    for s0 in starts:
        fs = [int(f) for f in frames if s0 <= f < s0 + win]
        cl = Dc.fuse([fine[f] for f in fs], _drift(poses, fs, rng, cfg), cfg.fusion_voxel)
        ff = _features(cl, cfg)
        if len(ff) >= cfg.min_points:
            frags[s0] = ff
            if keep_clouds:
                clouds[s0] = cl
    cand = [(a, b) for a in frags for b in frags if b >= a + win]
    rng.shuffle(cand)
    for a, b in cand:
        if n >= n_frag:
            break
        if rng.random() < 0.5:
            a, b = b, a
        pair = _accepted_pair(frags[a], frags[b], poses[a], poses[b], cfg.fragment_min_overlap,
                              cfg.fragment_easy, 1, cfg, rng)  # fmt: skip
        if pair is not None:
            n += 1
            yield ScenePair(pair, 1, abs(b - a), F.relative_pose(poses[a], poses[b]),
                            clouds.get(a), clouds.get(b))  # fmt: skip

    # frame pairs fill the rest
    tries = 0
    step = cfg.render_every
    while n < cfg.pairs_per_shard and tries < 50 * cfg.pairs_per_shard:
        tries += 1
        a = good[int(rng.integers(len(good)))]
        gap = int(rng.integers(cfg.frame_gap[0], cfg.frame_gap[1] + 1))
        gap = max(step, round(gap / step) * step)
        b = a + gap if rng.random() < 0.5 else a - gap
        if b not in feats or len(feats[b]) < cfg.min_points:
            continue
        pair = _accepted_pair(feats[a], feats[b], poses[a], poses[b], cfg.frame_min_overlap,
                              cfg.frame_easy, 0, cfg, rng)  # fmt: skip
        if pair is not None:
            n += 1
            yield ScenePair(pair, 0, gap, F.relative_pose(poses[a], poses[b]),
                            raw.get(a), raw.get(b))  # fmt: skip


def street_pairs(seed: int, index: int, cfg: GenConfig, keep_clouds: bool = False) -> Iterator[ScenePair]:
    """The accepted pairs of street scene (seed, index): a street, a drive along it, scans every
    `scan_spacing` metres; pairs of a scan and the first scan at least `pair_distance` metres on
    (the KITTI protocol's pairs, at least 10 m apart), and `odometry_fraction` of consecutive
    10 Hz frames. `gap` is the pair's distance in 10 Hz frames."""
    rng = np.random.default_rng([seed, index])
    street = Ld.make_street(rng, rng.uniform(*cfg.street_length), clutter=rng.uniform(*cfg.clutter))
    drive = Ld.make_drive(street, rng, tuple(cfg.drive_speed))
    lidar = Ld.Lidar(motion_distortion=cfg.motion_distortion)
    noise = rng.uniform(*cfg.noise)
    frame_s = 0.1  # 10 Hz
    times = np.arange(0.0, drive.times[-1] - lidar.sweep_s, frame_s)
    positions = drive.poses(times)[:, :3, 3]
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
    spacing = rng.uniform(*cfg.scan_spacing)
    n_odo = round(cfg.pairs_per_shard * cfg.odometry_fraction)
    n_far = cfg.pairs_per_shard - n_odo
    # enough scans that each gives about two pairs at least pair_distance apart, from a random start
    n_scans = int(np.ceil(n_far / 2 + cfg.pair_distance[1] / spacing))
    span = n_scans * spacing
    start = rng.uniform(0, max(travelled[-1] - span, 0))
    marks = start + spacing * np.arange(n_scans)
    chosen = sorted(
        set(np.searchsorted(travelled, marks[marks <= travelled[-1]]).clip(0, len(times) - 1).tolist())
    )
    feats: dict[int, F.CloudFeatures] = {}
    raw: dict[int, np.ndarray] = {}

    def features_of(f: int) -> F.CloudFeatures:
        if f not in feats:
            pts = Ld.scan(street, drive, times[f], lidar, rng, noise)
            if keep_clouds:
                raw[f] = pts
            feats[f] = _features(pts, cfg)
        return feats[f]

    poses = drive.poses(times)
    candidates = []
    for a in chosen:
        for _ in range(3):
            want = rng.uniform(*cfg.pair_distance)
            later = [b for b in chosen if b > a and np.linalg.norm(positions[b] - positions[a]) >= want]
            if later:
                candidates.append((a, later[0]))
    candidates = list(dict.fromkeys(candidates))  # distinct pairs, in order
    rng.shuffle(candidates)
    odometry = [(a, a + 1) for a in chosen if a + 1 < len(times)]
    rng.shuffle(odometry)
    # both orders of an odometry pair share its two scans: half as many scans for them
    odometry = [p for a, b in odometry[: -(-n_odo // 2)] for p in ((a, b), (b, a))]
    distant = [(a, b) if rng.random() < 0.5 else (b, a) for a, b in candidates * 2]
    n = 0
    for quota, pool in ((n_odo, odometry), (cfg.pairs_per_shard, distant)):
        for a, b in pool:
            if n >= quota:
                break
            fa, fb = features_of(a), features_of(b)
            if min(len(fa), len(fb)) < cfg.min_points:
                continue
            pair = _accepted_pair(
                fa, fb, poses[a], poses[b], cfg.frame_min_overlap, cfg.frame_easy, 0, cfg, rng
            )
            if pair is not None:
                n += 1
                yield ScenePair(
                    pair, 0, abs(b - a), F.relative_pose(poses[a], poses[b]), raw.get(a), raw.get(b)
                )


def generate_shard(seed: int, index: int, cfg: GenConfig) -> dict[str, np.ndarray]:
    """One shard: a room, a trajectory, frame pairs and fragment pairs from it."""
    pairs = [sp.pair for sp in scene_pairs(seed, index, cfg)]
    if len(pairs) < cfg.pairs_per_shard:  # a degenerate room: repeat what we have
        if not pairs:
            raise RuntimeError(f"shard {index}: no usable pair")
        pairs += [pairs[i % len(pairs)] for i in range(cfg.pairs_per_shard - len(pairs))]
    return D.stack_pairs(pairs)


def _work(args: tuple[int, int, str, dict]) -> tuple[int, float]:
    seed, index, out, cfgd = args
    path = D.shard_path(out, index)
    if path.exists():
        return index, 0.0
    t0 = time.time()
    cfg = GenConfig(**cfgd)
    arrays = generate_shard(seed, index, cfg)
    D.write_shard(path, arrays)
    return index, time.time() - t0


def run_synthetic(out: Path, seed: int, n_pairs: int, workers: int, cfg: GenConfig) -> None:
    n_shards = -(-n_pairs // cfg.pairs_per_shard)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"seed": seed, "pairs": n_pairs, "shards": n_shards, "config": asdict(cfg)}
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    todo = [(seed, i, str(out), asdict(cfg)) for i in range(n_shards)]
    todo = [t for t in todo if not D.shard_path(out, t[1]).exists()]
    print(f"{out}: {n_shards} shards, {len(todo)} to do, {workers} worker(s)", flush=True)
    t0 = time.time()
    pool = None
    if workers <= 1:
        it = map(_work, todo)
    else:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(workers)
        it = pool.imap_unordered(_work, todo)
    try:
        for done, (index, dt) in enumerate(it, start=1):
            el = time.time() - t0
            rate = done * cfg.pairs_per_shard / max(el, 1e-9)
            print(
                f"shard {index:05d} {dt:6.1f}s  [{done}/{len(todo)}]  {rate:.2f} pairs/s overall",
                flush=True,
            )
    finally:
        if pool is not None:
            pool.close()
            pool.join()


# ----------------------------------------------------------------------------- statistics


def _pct(x: np.ndarray) -> str:
    if len(x) == 0:
        return "n=0"
    q = np.percentile(x, [5, 25, 50, 75, 95])
    return f"n={len(x):6d} mean={x.mean():.3f} p5={q[0]:.3f} p25={q[1]:.3f} " + (
        f"p50={q[2]:.3f} p75={q[3]:.3f} p95={q[4]:.3f}"
    )


def print_stats(directory: Path) -> dict:
    ds = D.ShardDataset(directory)
    ir, ov, kind = ds.arrays("inlier_ratio"), ds.arrays("overlap"), ds.arrays("kind")
    out = {}
    print(f"{directory}: {len(ds.paths)} shards, {len(kind)} pairs")
    for k, name in ((0, "frame pairs"), (1, "fragment pairs")):
        m = kind == k
        print(f"{name:15s} {m.mean() * 100:5.1f}%")
        print(f"  inlier ratio  {_pct(ir[m])}")
        print(f"  overlap       {_pct(ov[m])}")
        out[name] = {"inlier_ratio": ir[m].tolist(), "overlap": ov[m].tolist()}
    edges = [0, 0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.6, 1.0]
    print("inlier-ratio histogram (frame / fragment pairs):")
    for lo, hi in itertools.pairwise(edges):
        a = np.mean((ir[kind == 0] >= lo) & (ir[kind == 0] < hi)) if (kind == 0).any() else 0
        b = np.mean((ir[kind == 1] >= lo) & (ir[kind == 1] < hi)) if (kind == 1).any() else 0
        print(f"  [{lo:.2f},{hi:.2f})  {a * 100:5.1f}%  {b * 100:5.1f}%  " + "#" * int(a * 60))
    return out


def real_check(directory: str | None = None) -> dict:
    """Print the FPFH inlier ratios of the shared real scans (same pipeline as training)."""
    res = realscans.real_scan_check(directory)
    b = res["bunny"]
    if b:
        ir = np.array([x[2] for x in b])
        ov = np.array([x[1] for x in b])
        print(f"stanford bunny (voxel {realscans.BUNNY['voxel']} m, inlier {realscans.BUNNY['inlier']} m):")
        for lo in (0.3, 0.1):
            print(f"  pairs with GT overlap >= {lo}: inlier ratio {_pct(ir[ov >= lo])}")
    for name, _, ir_, ov_ in res["lidar"]:
        print(f"lidar pair {name} (voxel 0.3 m, inlier 0.6 m): inlier ratio {ir_:.3f}, overlap {ov_:.2f}")
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--set", default="train", help="set name: $DETARNET_CACHE/data/<set>")
    ap.add_argument("--out-root", default=None, help="instead of $DETARNET_CACHE/data")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pairs", type=int, default=20000)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--pairs-per-shard", type=int, default=256)
    ap.add_argument("--config", default=None, help="JSON file overriding GenConfig fields")
    ap.add_argument("--stats", action="store_true", help="print distributions of an existing set")
    ap.add_argument(
        "--real-check", nargs="?", const="", default=None, metavar="DIR",
        help="FPFH inlier ratios of the shared real scans (default ../shared/data)",
    )  # fmt: skip
    ap.add_argument("--from-3dmatch", default=None, metavar="DIR")
    ap.add_argument("--from-frames", default=None, metavar="DIR")
    ap.add_argument("--from-kitti", default=None, metavar="DIR")
    ap.add_argument("--fx", type=float, default=585.0)
    ap.add_argument("--fy", type=float, default=585.0)
    ap.add_argument("--cx", type=float, default=320.0)
    ap.add_argument("--cy", type=float, default=240.0)
    ap.add_argument("--depth-scale", type=float, default=1000.0, help="depth PNG units per metre")
    a = ap.parse_args(argv)
    if a.real_check is not None:
        real_check(a.real_check or None)
        return 0
    out = D.set_dir(a.set, a.out_root)
    if a.stats:
        print_stats(out)
        return 0
    if a.from_3dmatch or a.from_frames or a.from_kitti:
        t0 = time.time()
        if a.from_3dmatch:
            n = converters.convert_3dmatch(a.from_3dmatch, out, seed=a.seed, per_shard=a.pairs_per_shard)
        elif a.from_frames:
            intr = (a.fx, a.fy, a.cx, a.cy)
            n = converters.convert_frames(
                a.from_frames,
                out,
                intrinsics=intr,
                depth_scale=a.depth_scale,
                seed=a.seed,
                n_pairs=a.pairs,
                per_shard=a.pairs_per_shard,
            )
        else:
            n = converters.convert_kitti(a.from_kitti, out, seed=a.seed, per_shard=a.pairs_per_shard)
        print(f"wrote {n} pairs to {out} in {time.time() - t0:.0f}s")
        print_stats(out)
        return 0
    cfg = GenConfig(pairs_per_shard=a.pairs_per_shard)
    if a.config:
        over = json.loads(Path(a.config).read_text())
        cfg = GenConfig(**{**asdict(cfg), **over})
    run_synthetic(out, a.seed, a.pairs, a.workers, cfg)
    print_stats(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
