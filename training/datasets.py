"""Shard cache (the ARCHITECTURE.md shard contract) and loaders for real data formats.

Shards are plain npz files so that training, evaluation and the loaders share one format and
nothing here needs torch. Real data (3DMatch fragments, SUN3D / 7-Scenes frame folders,
KITTI odometry) is turned into shards through the same `features` pipeline as the generated
data, so a user with real scans trains on them with one command (see generate.py).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from . import features as F

FIELDS = {
    "correspondences": np.float32,
    "labels": np.uint8,
    "rotation": np.float32,
    "translation": np.float32,
    "inlier_ratio": np.float32,
    "overlap": np.float32,
    "kind": np.uint8,
}


# ----------------------------------------------------------------------------- shard cache


def cache_dir() -> Path:
    return Path(os.environ.get("DETARNET_CACHE", Path.home() / ".cache" / "detarnet"))


def set_dir(name: str, root: Path | str | None = None) -> Path:
    """`$DETARNET_CACHE/data/<name>` (or `<root>/<name>`)."""
    return (Path(root) if root is not None else cache_dir() / "data") / name


def shard_path(directory: Path | str, index: int) -> Path:
    return Path(directory) / f"shard-{index:05d}.npz"


def stack_pairs(pairs: list[F.Pair]) -> dict[str, np.ndarray]:
    """List of Pair -> the shard contract's arrays."""
    return {
        "correspondences": np.stack([p.correspondences for p in pairs]).astype(np.float32),
        "labels": np.stack([p.labels for p in pairs]).astype(np.uint8),
        "rotation": np.stack([p.rotation for p in pairs]).astype(np.float32),
        "translation": np.stack([p.translation for p in pairs]).astype(np.float32),
        "inlier_ratio": np.array([p.inlier_ratio for p in pairs], np.float32),
        "overlap": np.array([p.overlap for p in pairs], np.float32),
        "kind": np.array([p.kind for p in pairs], np.uint8),
    }


def augment_rigid(
    pair: dict[str, np.ndarray],
    rng: np.random.Generator,
    max_angle: float = np.pi,
    max_shift: float = 1.0,
) -> dict[str, np.ndarray]:
    """Move source and target by independent random rigid motions; labels stay valid.

    x' = P x + p, y' = Q y + q  =>  R' = Q R P^T, t' = Q t + q - R' p. Angles are uniform in
    [0, max_angle] about uniform axes, shifts uniform in [-max_shift, max_shift]^3."""
    from .synth import random_rotation

    out = dict(pair)
    c = pair["correspondences"].astype(np.float64)
    p_rot, q_rot = random_rotation(rng, max_angle), random_rotation(rng, max_angle)
    p_t, q_t = rng.uniform(-max_shift, max_shift, (2, 3))
    x = c[..., :3] @ p_rot.T + p_t
    y = c[..., 3:] @ q_rot.T + q_t
    r = q_rot @ pair["rotation"].astype(np.float64) @ p_rot.T
    t = q_rot @ pair["translation"].astype(np.float64) + q_t - r @ p_t
    out["correspondences"] = np.concatenate([x, y], axis=-1).astype(np.float32)
    out["rotation"] = r.astype(np.float32)
    out["translation"] = t.astype(np.float32)
    return out


def write_shard(path: Path | str, arrays: dict[str, np.ndarray]) -> Path:
    """Atomic write (temporary file + rename), so a killed run never leaves half a shard."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    check_shard(arrays)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **{k: np.ascontiguousarray(arrays[k], FIELDS[k]) for k in FIELDS})
    os.replace(tmp, path)
    return path


def check_shard(a: dict[str, np.ndarray]) -> None:
    """Raise if arrays do not follow the shard contract."""
    p, n = a["correspondences"].shape[:2]
    want = {
        "correspondences": (p, n, 6),
        "labels": (p, n),
        "rotation": (p, 3, 3),
        "translation": (p, 3),
        "inlier_ratio": (p,),
        "overlap": (p,),
        "kind": (p,),
    }
    for k, shape in want.items():
        if k not in a:
            raise ValueError(f"shard lacks {k}")
        if tuple(a[k].shape) != shape:
            raise ValueError(f"{k} has shape {a[k].shape}, want {shape}")


def read_shard(path: Path | str) -> dict[str, np.ndarray]:
    """All arrays of one shard (numpy, contract dtypes)."""
    with np.load(path) as z:
        return {k: z[k] for k in FIELDS}


def list_shards(directory: Path | str) -> list[Path]:
    return sorted(Path(directory).glob("shard-*.npz"))


class ShardDataset:
    """Framework-light view over a set's shards: len(), [i] -> dict of one pair, iteration.

    Shards are opened lazily and a few are kept in memory (`cache_shards`), so random access
    over a whole set stays cheap; for epoch-style reading prefer `iter_shuffled`, which
    shuffles pairs within a window of shards (pairs of one shard come from one room)."""

    def __init__(self, directory: Path | str, cache_shards: int = 4) -> None:
        self.paths = list_shards(directory)
        if not self.paths:
            raise FileNotFoundError(f"no shards in {directory}")
        self.sizes = []
        for p in self.paths:
            with np.load(p) as z:
                self.sizes.append(int(z["kind"].shape[0]))
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)])
        self._cache: dict[int, dict[str, np.ndarray]] = {}
        self._order: list[int] = []
        self.cache_shards = cache_shards

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def shard(self, s: int) -> dict[str, np.ndarray]:
        if s not in self._cache:
            if len(self._order) >= self.cache_shards:
                self._cache.pop(self._order.pop(0))
            self._cache[s] = read_shard(self.paths[s])
            self._order.append(s)
        return self._cache[s]

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        if i < 0:
            i += len(self)
        s = int(np.searchsorted(self.offsets, i, side="right") - 1)
        a = self.shard(s)
        j = i - int(self.offsets[s])
        return {k: v[j] for k, v in a.items()}

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        for i in range(len(self)):
            yield self[i]

    def iter_shuffled(self, seed: int = 0, window: int = 4) -> Iterator[dict[str, np.ndarray]]:
        rng = np.random.default_rng(seed)
        order = rng.permutation(len(self.paths))
        for w in range(0, len(order), window):
            arrays = [read_shard(self.paths[s]) for s in order[w : w + window]]
            merged = {k: np.concatenate([a[k] for a in arrays]) for k in FIELDS}
            for j in rng.permutation(len(merged["kind"])):
                yield {k: v[j] for k, v in merged.items()}

    def arrays(self, key: str) -> np.ndarray:
        """One field over the whole set, e.g. arrays('inlier_ratio')."""
        out = []
        for p in self.paths:
            with np.load(p) as z:
                out.append(z[key])
        return np.concatenate(out)


# ----------------------------------------------------------------------------- file readers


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


def write_log(path: Path | str, entries: list[tuple[int, int, np.ndarray]], n: int) -> None:
    lines = []
    for i, j, t in entries:
        lines.append(f"{i}\t{j}\t{n}")
        lines += ["\t".join(f"{v:.8e}" for v in row) for row in np.asarray(t)]
    Path(path).write_text("\n".join(lines) + "\n")


# ----------------------------------------------------------------------------- converters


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


# ----------------------------------------------------------------------------- real scans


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
        cache: dict[int, F.CloudFeatures] = {}
        for name, s, t, tr, ov in load_bunny_pairs(d / "stanford_bunny", 0.0):
            fs = [
                cache.setdefault(
                    id(p),
                    F.compute_features(
                        p, BUNNY["voxel"], (0.0, 0.0, 1.0), BUNNY["normal_radius"],
                        BUNNY["fpfh_radius"],
                    ),
                )
                for p in (s, t)
            ]  # fmt: skip
            p = F.make_pair(fs[0], fs[1], tr[:3, :3], tr[:3, 3], np.random.default_rng(seed),
                            inlier=BUNNY["inlier"], overlap_radius=2 * BUNNY["voxel"])  # fmt: skip
            res["bunny"].append((name, ov, p.inlier_ratio, p.overlap))
    if (d / "lidar_pair").is_dir():
        s, t, tr = load_lidar_pair(d / "lidar_pair")
        p = F.real_pair(s, t, tr, voxel=F.OUTDOOR["voxel"], inlier=F.OUTDOOR["inlier"], seed=seed)
        res["lidar"].append(("251371071->251370668", None, p.inlier_ratio, p.overlap))
    return res
