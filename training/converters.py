"""Real data into shards: file readers (PLY, PCD, 3DMatch logs, depth PNGs, KITTI poses and
calibration) and converters of 3DMatch fragments, SUN3D / 7-Scenes frame folders and KITTI
odometry, each through the same `features` pipeline as the generated data, so a user with real
scans trains on them with one command (generate.py, DATA.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import features as F
from .datasets import shard_path, stack_pairs, write_shard


def read_ply_points(path: Path | str) -> np.ndarray:
    """xyz of a PLY (ASCII or binary, optionally .gz) as float32 [N,3]."""
    path = Path(path)
    if path.suffix == ".gz":
        import gzip

        with gzip.open(path, "rb") as fh:
            raw = fh.read()
    else:
        raw = path.read_bytes()
    end = raw.index(b"end_header") + len(b"end_header")
    while raw[end : end + 1] in (b"\r", b"\n"):
        end += 1
    header = raw[:end].decode("ascii", "replace").splitlines()
    fmt = next(h.split()[1] for h in header if h.startswith("format"))
    n, props, in_vertex = 0, [], False
    for h in header:
        t = h.split()
        if t[:2] == ["element", "vertex"]:
            n, in_vertex = int(t[2]), True
        elif t and t[0] == "element":
            in_vertex = False
        elif t and t[0] == "property" and in_vertex:
            props.append((t[-1], t[1]))
    names = [p[0] for p in props]
    cols = [names.index(c) for c in ("x", "y", "z")]
    if fmt == "ascii":
        lines = raw[end:].decode("ascii").splitlines()[:n]
        a = np.array([ln.split()[: len(props)] for ln in lines], dtype=np.float64)
        return a[:, cols].astype(np.float32)
    kinds = {
        "float": "f4", "float32": "f4", "double": "f8", "float64": "f8", "uchar": "u1",
        "uint8": "u1", "char": "i1", "int8": "i1", "short": "i2", "int16": "i2",
        "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    }  # fmt: skip
    order = "<" if "little" in fmt else ">"
    dt = np.dtype([(nm, order + kinds[ty]) for nm, ty in props])
    a = np.frombuffer(raw, dtype=dt, count=n, offset=end)
    return np.stack([a["x"], a["y"], a["z"]], axis=1).astype(np.float32)


def read_pcd_points(path: Path | str) -> np.ndarray:
    """xyz of a PCD file (ascii or binary, float fields) as float32 [N,3]."""
    raw = Path(path).read_bytes()
    head, fields, sizes, types, counts, n = 0, [], [], [], [], 0
    data = "ascii"
    for line in raw.split(b"\n"):
        head += len(line) + 1
        t = line.decode("ascii", "replace").split()
        if not t or t[0].startswith("#"):
            continue
        key, vals = t[0].upper(), t[1:]
        if key == "FIELDS":
            fields = vals
        elif key == "SIZE":
            sizes = [int(v) for v in vals]
        elif key == "TYPE":
            types = vals
        elif key == "COUNT":
            counts = [int(v) for v in vals]
        elif key == "POINTS":
            n = int(vals[0])
        elif key == "DATA":
            data = vals[0]
            break
    counts = counts or [1] * len(fields)
    if data == "ascii":
        a = np.loadtxt(raw[head:].decode().splitlines(), ndmin=2)
        idx = np.cumsum([0] + counts)[:-1]
        return a[:, [idx[fields.index(c)] for c in "xyz"]].astype(np.float32)
    if data != "binary":
        raise ValueError(f"{path}: PCD DATA {data} not supported (use ascii or binary)")
    tmap = {"F": "f", "I": "i", "U": "u"}
    dt = np.dtype(
        [(f, f"<{tmap[t]}{s}", (c,)) for f, s, t, c in zip(fields, sizes, types, counts, strict=True)]
    )
    a = np.frombuffer(raw, dtype=dt, count=n, offset=head)
    pts = np.stack([a[c][:, 0] for c in "xyz"], axis=1).astype(np.float32)
    return pts[np.isfinite(pts).all(axis=1)]


def read_log(path: Path | str) -> list[tuple[int, int, np.ndarray]]:
    """3DMatch / Redwood .log: blocks of 'i j n' and a 4x4 matrix."""
    rows = [ln.split() for ln in Path(path).read_text().splitlines() if ln.strip()]
    out = []
    for k in range(0, len(rows) - 4, 5):
        i, j = int(rows[k][0]), int(rows[k][1])
        t = np.array(rows[k + 1 : k + 5], dtype=np.float64)
        out.append((i, j, t))
    return out


class _ShardSink:
    """Collects pairs and writes full shards (and the remainder at close)."""

    def __init__(self, out: Path, per_shard: int) -> None:
        self.out, self.per_shard = Path(out), per_shard
        self.buf: list[F.Pair] = []
        self.index = 0
        self.total = 0

    def add(self, p: F.Pair) -> None:
        self.buf.append(p)
        if len(self.buf) >= self.per_shard:
            self.flush()

    def flush(self) -> None:
        if self.buf:
            write_shard(shard_path(self.out, self.index), stack_pairs(self.buf))
            self.index += 1
            self.total += len(self.buf)
            self.buf = []


def _fragment_dirs(root: Path) -> list[tuple[Path, Path]]:
    """(fragment folder, gt.log) for each scene under a 3DMatch-style tree."""
    out = []
    for log in sorted(root.rglob("gt.log")):
        d = log.parent
        if not list(d.glob("cloud_bin_*.ply")):
            alt = d.parent / d.name.replace("-evaluation", "")
            d = alt if list(alt.glob("cloud_bin_*.ply")) else d
        out.append((d, log))
    return out


def convert_3dmatch(
    root: Path | str,
    out: Path | str,
    seed: int = 0,
    per_shard: int = 256,
    voxel: float = 0.05,
    inlier: float = 0.1,
    log_maps: str = "j_to_i",
) -> int:
    """3DMatch fragments (cloud_bin_*.ply + gt.log per scene) -> fragment-pair shards.

    A gt.log block 'i j n' + T is read as T mapping cloud_bin_j into cloud_bin_i (the
    Redwood / 3DMatch benchmark convention), so source = j, target = i. log_maps='i_to_j'
    flips it; 'auto' picks, per pair, the direction with the larger overlap."""
    sink = _ShardSink(Path(out), per_shard)
    rng = np.random.default_rng(seed)
    for frag_dir, log in _fragment_dirs(Path(root)):
        cache: dict[int, F.CloudFeatures] = {}

        def feats(k: int, frag_dir=frag_dir, cache=cache) -> F.CloudFeatures:
            if k not in cache:
                pts = read_ply_points(frag_dir / f"cloud_bin_{k}.ply")
                cache[k] = F.compute_features(pts, voxel, viewpoint=(0.0, 0.0, 0.0))
            return cache[k]

        for i, j, t in read_log(log):
            src, tgt, tt = feats(j), feats(i), t
            if log_maps == "i_to_j":
                src, tgt = tgt, src
            elif log_maps == "auto":
                inv = np.linalg.inv(t)
                a = F.overlap_ratio(src, tgt, t[:3, :3], t[:3, 3], 2 * voxel)
                b = F.overlap_ratio(tgt, src, inv[:3, :3], inv[:3, 3], 2 * voxel)
                if b > a:
                    src, tgt = tgt, src
            sink.add(F.make_pair(src, tgt, tt[:3, :3], tt[:3, 3], rng, inlier=inlier, kind=1))
    sink.flush()
    return sink.total


def _read_depth_png(path: Path) -> np.ndarray:
    import open3d as o3d

    return np.asarray(o3d.io.read_image(str(path)))


def _find_intrinsics(folder: Path) -> tuple[float, float, float, float] | None:
    for d in (folder, *folder.parents):
        f = d / "camera-intrinsics.txt"
        if f.exists():
            k = np.loadtxt(f)
            return float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
        if d == folder.parent.parent:
            break
    return None


def find_frame_sequences(root: Path | str) -> dict[Path, list[tuple[Path, Path]]]:
    """Sequences of (depth png, camera-to-world pose txt), sorted by frame name.

    Recognised layouts: 7-Scenes / 3DMatch rgbd (frame-XXXXXX.depth.png + frame-XXXXXX.pose.txt),
    and SUN3D-like folders depth/<name>.png + pose/<name>.txt."""
    seqs: dict[Path, list[tuple[Path, Path]]] = {}
    root = Path(root)
    for dp in sorted(root.rglob("*.depth.png")):
        pose = dp.with_name(dp.name.replace(".depth.png", ".pose.txt"))
        if pose.exists():
            seqs.setdefault(dp.parent, []).append((dp, pose))
    for ddir in sorted(root.rglob("depth")):
        pdir = ddir.parent / "pose"
        if ddir.is_dir() and pdir.is_dir():
            for dp in sorted(ddir.glob("*.png")):
                pose = pdir / (dp.stem + ".txt")
                if pose.exists():
                    seqs.setdefault(ddir.parent, []).append((dp, pose))
    return seqs


def depth_to_points(
    depth: np.ndarray,
    intrinsics: tuple[float, float, float, float],
    depth_scale: float = 1000.0,
    z_min: float = 0.1,
    z_max: float = 4.0,
) -> np.ndarray:
    """Depth image in sensor units -> camera-frame points (metres), with the depth cut."""
    fx, fy, cx, cy = intrinsics
    z = depth.astype(np.float32) / depth_scale
    v, u = np.nonzero((z > z_min) & (z <= z_max))
    zz = z[v, u]
    return np.stack([(u - cx) / fx * zz, (v - cy) / fy * zz, zz], axis=1).astype(np.float32)


def convert_frames(
    root: Path | str,
    out: Path | str,
    intrinsics: tuple[float, float, float, float] = (585.0, 585.0, 320.0, 240.0),
    depth_scale: float = 1000.0,
    seed: int = 0,
    n_pairs: int = 20000,
    per_shard: int = 256,
    gap: tuple[int, int] = (10, 100),
    min_overlap: float = 0.3,
    voxel: float = 0.05,
    inlier: float = 0.1,
    z_max: float = 4.0,
) -> int:
    """SUN3D / 7-Scenes frame folders -> frame-pair shards (pairs `gap` frames apart).

    A camera-intrinsics.txt (3x3) next to or above a sequence overrides `intrinsics`."""
    seqs = find_frame_sequences(root)
    if not seqs:
        raise FileNotFoundError(f"no depth frames with poses under {root}")
    sink = _ShardSink(Path(out), per_shard)
    rng = np.random.default_rng(seed)
    total = sum(len(v) for v in seqs.values())
    for folder, frames in seqs.items():
        intr = _find_intrinsics(folder) or intrinsics
        want = max(1, round(n_pairs * len(frames) / total))
        cache: dict[int, tuple[F.CloudFeatures, np.ndarray]] = {}

        def get(k: int, frames=frames, cache=cache, intr=intr):
            if k not in cache:
                d = _read_depth_png(frames[k][0])
                pose = np.loadtxt(frames[k][1]).reshape(4, 4)
                pts = depth_to_points(d, intr, depth_scale, z_max=z_max)
                cache[k] = (F.compute_features(pts, voxel), pose)
            return cache[k]

        made, tries = 0, 0
        n = len(frames)
        lo, hi = min(gap[0], n - 1), min(gap[1], n - 1)
        if hi < 1:
            continue
        while made < want and tries < 20 * want:
            tries += 1
            a = int(rng.integers(n))
            g = int(rng.integers(max(1, lo), hi + 1))
            b = a + g if a + g < n else a - g
            if b < 0 or b >= n:
                continue
            (fa, pa), (fb, pb) = get(a), get(b)
            if not (np.isfinite(pa).all() and np.isfinite(pb).all()) or min(len(fa), len(fb)) < 50:
                continue
            t = F.relative_pose(pa, pb)
            ov = F.overlap_ratio(fa, fb, t[:3, :3], t[:3, 3], 2 * voxel)
            if ov < min_overlap:
                continue
            sink.add(F.make_pair(fa, fb, t[:3, :3], t[:3, 3], rng, inlier=inlier, kind=0, overlap=ov))
            made += 1
    sink.flush()
    return sink.total


def read_kitti_poses(path: Path | str) -> np.ndarray:
    """KITTI poses file (3x4 row-major per line) -> [N,4,4]."""
    a = np.loadtxt(path).reshape(-1, 3, 4)
    out = np.tile(np.eye(4), (len(a), 1, 1))
    out[:, :3, :] = a
    return out


def read_kitti_calib(path: Path | str) -> np.ndarray:
    """Tr (velodyne -> camera 0) from a KITTI calib.txt, [4,4]."""
    for line in Path(path).read_text().splitlines():
        if line.startswith("Tr:"):
            t = np.eye(4)
            t[:3, :] = np.array(line.split()[1:], dtype=np.float64).reshape(3, 4)
            return t
    return np.eye(4)


def convert_kitti(
    root: Path | str,
    out: Path | str,
    seed: int = 0,
    per_shard: int = 256,
    sequences: list[str] | None = None,
    min_dist: float = 10.0,
    voxel: float = 0.30,
    inlier: float = 0.6,
    refine: bool = True,
) -> int:
    """KITTI odometry (sequences/XX/velodyne/*.bin, poses/XX.txt, sequences/XX/calib.txt) ->
    pairs of scans at least `min_dist` metres apart (the FCGF protocol), optionally with the
    ground-truth motion refined by ICP (KITTI poses are off by decimetres)."""
    import open3d as o3d

    root = Path(root)
    seq_root = root / "sequences" if (root / "sequences").is_dir() else root
    pose_root = root / "poses"
    sink = _ShardSink(Path(out), per_shard)
    rng = np.random.default_rng(seed)
    names = sequences or sorted(p.name for p in seq_root.iterdir() if (p / "velodyne").is_dir())
    for s in names:
        pf = pose_root / f"{s}.txt"
        if not pf.exists():
            pf = seq_root / s / "poses.txt"
        if not pf.exists():
            continue
        poses = read_kitti_poses(pf)
        calib = seq_root / s / "calib.txt"
        tr = read_kitti_calib(calib) if calib.exists() else np.eye(4)
        velo = poses @ tr  # velodyne -> world (camera-0 world)
        bins = sorted((seq_root / s / "velodyne").glob("*.bin"))
        i = 0
        while i < min(len(bins), len(velo)):
            j = i + 1
            while j < len(bins) and np.linalg.norm(velo[j, :3, 3] - velo[i, :3, 3]) < min_dist:
                j += 1
            if j >= len(bins):
                break
            a = np.fromfile(bins[i], dtype=np.float32).reshape(-1, 4)[:, :3]
            b = np.fromfile(bins[j], dtype=np.float32).reshape(-1, 4)[:, :3]
            t = F.relative_pose(velo[i], velo[j])
            if refine:
                pa = F.to_pcd(a).voxel_down_sample(0.05)
                pb = F.to_pcd(b).voxel_down_sample(0.05)
                r = o3d.pipelines.registration.registration_icp(
                    pa, pb, 0.2, t, o3d.pipelines.registration.TransformationEstimationPointToPoint(),
                    o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=200),
                )  # fmt: skip
                t = r.transformation
            fa = F.compute_features(a, voxel)
            fb = F.compute_features(b, voxel)
            sink.add(F.make_pair(fa, fb, t[:3, :3], t[:3, 3], rng, inlier=inlier, kind=0))
            i = j
    sink.flush()
    return sink.total
