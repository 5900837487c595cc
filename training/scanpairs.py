"""Held-out raw scan pairs with ground truth, and the offline binary's registration on them.

    python -m training.scanpairs generate --set clouds-gap100 --seed 9100 --pairs 40 \\
        --config training/configs/data-gap100.json --per-scene 10
    python -m training.scanpairs evaluate --set clouds-gap100 --out training/results/clouds-gap100.json
    python -m training.scanpairs pair SRC.pcd TGT.pcd --gt relative.txt --voxel 0.3 --out X.json

Shards keep only the 2560 sampled correspondences, so they can score the network but not
the service's clouds-in path (its own voxel grid, normals, FPFH, both-way matching, ICP).
These pairs keep the clouds themselves: a frame's raw back-projected points, or a fused
fragment, each in its own first camera's frame. They come from generate.scene_pairs, the
very generator the shards use, so a set is the same distribution as training data.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from . import datasets as D
from . import generate as G
from . import metrics as M
from .features import N_CORR

BINARY = Path(os.environ.get("DETARNET_BIN", Path(__file__).resolve().parents[1] / "target/release/detarnet"))

# The service's default cap on a scan pair's correspondences (`--max-candidates`: 4 x the
# network's N).
MAX_CANDIDATES = 4 * N_CORR
# name -> extra arguments of `detarnet register`, from what /register sees to the full path;
# each the first search alone, since the second pass (a wide search wherever the first answer is
# not valid) would give every setting the full path's matching and blur what the inputs buy.
SETTINGS = {
    "correspondences-only": ["--matching", "sampled", "--no-icp", "--no-second-pass"],
    "both-no-icp": ["--matching", "both", "--no-icp", "--no-second-pass"],
    "sampled-icp": ["--matching", "sampled", "--no-second-pass"],
    "clouds-in": ["--matching", "both", "--no-second-pass"],
}


def pair_path(directory: Path, i: int) -> Path:
    return directory / f"pair-{i:05d}.npz"


def generate(directory: Path, seed: int, n_pairs: int, cfg: G.GenConfig) -> int:
    """Write n_pairs pairs, cfg.pairs_per_shard per scene (scene i is generate's shard i of
    `seed`: keep seeds away from training's so the rooms are unseen)."""
    directory.mkdir(parents=True, exist_ok=True)
    meta = {"seed": seed, "pairs": n_pairs, "config": asdict(cfg)}
    (directory / "meta.json").write_text(json.dumps(meta, indent=1))
    n, scene, t0 = 0, 0, time.time()
    while n < n_pairs:
        got = 0
        for sp in G.scene_pairs(seed, scene, cfg, keep_clouds=True):
            np.savez(
                pair_path(directory, n),
                source=sp.source.astype(np.float32),
                target=sp.target.astype(np.float32),
                transform=sp.transform.astype(np.float64),
                kind=np.int64(sp.kind),
                gap=np.int64(sp.gap),
                overlap=np.float64(sp.pair.overlap),
                inlier_ratio=np.float64(sp.pair.inlier_ratio),  # of the 2560 sampled, as trained
                scene=np.int64(scene),
            )
            n, got = n + 1, got + 1
            if n >= n_pairs:
                break
        print(f"scene {scene}: {got} pairs, {n}/{n_pairs} after {time.time() - t0:.0f}s", flush=True)
        scene += 1
        if scene > 10 * n_pairs:
            raise RuntimeError("scenes give no pairs; check the config")
    return n


def register(src: str, tgt: str, args: list[str], retries: int = 30) -> tuple[np.ndarray, float, str]:
    """Run `detarnet register`; (4x4 or NaNs, wall seconds, stderr summary). Waits when the
    binary is missing, since another engineer may be rebuilding it."""
    for _ in range(retries):
        if BINARY.exists():
            t0 = time.perf_counter()
            try:
                p = subprocess.run(
                    [str(BINARY), "register", src, tgt, *args], check=False, capture_output=True, text=True
                )
            except OSError:  # being replaced (ETXTBSY) or vanished between the check and the exec
                time.sleep(10)
                continue
            dt = time.perf_counter() - t0
            if p.returncode != 0:
                return np.full((4, 4), np.nan), dt, p.stderr.strip()[-300:]
            t = np.array([[float(v) for v in line.split()] for line in p.stdout.strip().splitlines()[:4]])
            return t, dt, p.stderr.strip()[-300:]
        time.sleep(10)
    raise FileNotFoundError(BINARY)


@contextlib.contextmanager
def scan_files(source: np.ndarray, target: np.ndarray):
    """Two scans as float32 NPY files in a temporary folder: (the folder, source's path, target's)."""
    with tempfile.TemporaryDirectory() as tmp:
        src, tgt = f"{tmp}/source.npy", f"{tmp}/target.npy"
        np.save(src, source.astype(np.float32))
        np.save(tgt, target.astype(np.float32))
        yield tmp, src, tgt


def run(*args: str, binary: Path | str = BINARY) -> str:
    """The standard output of `detarnet ARGS`; a RuntimeError with the end of its standard
    error where it fails."""
    p = subprocess.run([str(binary), *args], check=False, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{binary} {' '.join(args[:3])}: {p.stderr.strip()[-400:]}")
    return p.stdout


def correspondences(source: np.ndarray, target: np.ndarray, voxel: float) -> np.ndarray:
    """The rows [K, 6] `/register/clouds` weighs for two scans by default (`detarnet
    correspondences`: both-way FPFH matching, the network's sampled N first, at most
    `MAX_CANDIDATES`), each scan seen from its own frame's origin."""
    with scan_files(source, target) as (tmp, src, tgt):
        out = f"{tmp}/rows.npy"
        run(
            "correspondences",
            src,
            tgt,
            "--voxel",
            str(voxel),
            "--max-candidates",
            str(MAX_CANDIDATES),
            "-o",
            out,
        )
        return np.load(out)


def voxels(cloud: np.ndarray, voxel: float) -> np.ndarray:
    """A scan's voxel centroids [M, 3] as `/register/clouds` makes them (`detarnet features`),
    in the order of its voxels."""
    with tempfile.TemporaryDirectory() as tmp:
        np.save(f"{tmp}/cloud.npy", cloud.astype(np.float32))
        run("features", f"{tmp}/cloud.npy", "--voxel", str(voxel), "--output", f"{tmp}/features.npy")
        return np.load(f"{tmp}/features.npy")[:, :3].astype(np.float64)


def served(source: np.ndarray, target: np.ndarray, voxel: float, onnx: Path) -> dict:
    """The answer `/register/clouds` gives two scans from its first search (`detarnet register
    --json --no-second-pass`) with the model of `onnx` and its card, refined on the scans."""
    with scan_files(source, target) as (_, src, tgt):
        model = ["--model-dir", str(onnx.parent), "--model", onnx.stem]
        return json.loads(
            run("register", src, tgt, "--voxel", str(voxel), *model, "--json", "--no-second-pass")
        )


def errors(t_gt: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    if not np.all(np.isfinite(t)):
        return float("nan"), float("nan")
    return float(M.rotation_error_deg(t_gt[:3, :3], t[:3, :3])), float(
        M.translation_error(t_gt[:3, 3], t[:3, 3])
    )


def run_settings(src: str, tgt: str, t_gt: np.ndarray, extra: list[str]) -> dict:
    """All SETTINGS on one pair: per setting RE, TE, seconds, success."""
    out = {}
    for name, args in SETTINGS.items():
        t, dt, log = register(src, tgt, args + extra)
        re, te = errors(t_gt, t)
        ok = bool(re < M.RECALL_RE_DEG and te < M.RECALL_TE_M)
        out[name] = {"re_deg": re, "te_m": te, "seconds": dt, "ok": ok, "log": log}
    return out


def summarize(per_pair: list[dict]) -> dict:
    """Per setting: metrics.summarize plus median seconds per call."""
    out = {}
    for name in SETTINGS:
        re = np.array([p[name]["re_deg"] for p in per_pair])
        te = np.array([p[name]["te_m"] for p in per_pair])
        s = M.summarize(re, te)
        s["median_seconds"] = float(np.median([p[name]["seconds"] for p in per_pair]))
        out[name] = s
    return out


def _print(summary: dict) -> None:
    print(f"{'setting':22s} {'recall':>7s} {'mAP':>6s} {'medRE':>7s} {'medTE':>7s} {'med s':>6s}")
    for name, s in summary.items():
        print(
            f"{name:22s} {100 * s['recall']:6.1f}% {s['map']:6.1f} {s['median_re_deg']:7.2f} "
            f"{s['median_te_m']:7.3f} {s['median_seconds']:6.2f}"
        )


def evaluate(directory: Path, limit: int | None, out: Path | None, voxel: float) -> dict:
    paths = sorted(directory.glob("pair-*.npz"))[:limit]
    per_pair = []
    for i, path in enumerate(paths):
        z = np.load(path)
        r = {"pair": path.name, "kind": int(z["kind"]), "gap": int(z["gap"]),
             "overlap": float(z["overlap"]), "inlier_ratio": float(z["inlier_ratio"]),
             "source_points": len(z["source"]), "target_points": len(z["target"])}  # fmt: skip
        with scan_files(z["source"], z["target"]) as (_, src, tgt):
            r.update(run_settings(src, tgt, z["transform"], ["--voxel", str(voxel)]))
        per_pair.append(r)
        oks = " ".join(f"{n}={'ok' if r[n]['ok'] else '--'}" for n in SETTINGS)
        print(f"[{i + 1}/{len(paths)}] {path.name} ir={r['inlier_ratio']:.3f} {oks}", flush=True)
    ir = np.array([p["inlier_ratio"] for p in per_pair])
    res = {
        "set": directory.name,
        "pairs": len(per_pair),
        "median_inlier_ratio": float(np.median(ir)),
        "share_under_5pct_inliers": float(np.mean(ir < 0.05)),
        "settings": summarize(per_pair),
        "per_pair": per_pair,
    }
    _report(res, out)
    return res


def _report(res: dict, out: Path | None) -> None:
    if "median_inlier_ratio" in res:
        print(f"{res['set']}: {res['pairs']} pairs, median inlier ratio {res['median_inlier_ratio']:.3f}, "
              f"{100 * res['share_under_5pct_inliers']:.0f}% under 5%")  # fmt: skip
    _print(res["settings"])
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=1))
        print(f"wrote {out}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="write raw scan pairs to $DETARNET_CACHE/data/<set>")
    g.add_argument("--set", required=True)
    g.add_argument("--seed", type=int, default=9100)
    g.add_argument("--pairs", type=int, default=40)
    g.add_argument("--config", default=None, help="JSON file overriding GenConfig fields")
    g.add_argument("--per-scene", type=int, default=10, help="pairs per scene (GenConfig.pairs_per_shard)")
    g.add_argument("--override", default="{}", help="JSON overriding GenConfig after --config")
    e = sub.add_parser("evaluate", help="register a set's pairs with every setting")
    e.add_argument("--set", required=True)
    e.add_argument("--pairs", type=int, default=None)
    e.add_argument("--voxel", type=float, default=0.05)
    e.add_argument("--out", default=None)
    p = sub.add_parser("pair", help="one pair of scan files with a ground-truth 4x4 (target <- source)")
    p.add_argument("source")
    p.add_argument("target")
    p.add_argument("--gt", required=True)
    p.add_argument("--voxel", type=float, default=0.05)
    p.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.cmd == "generate":
        over = json.loads(Path(a.config).read_text()) if a.config else {}
        over = {**over, "pairs_per_shard": a.per_scene, **json.loads(a.override)}
        cfg = G.GenConfig(**{**asdict(G.GenConfig()), **over})
        generate(D.set_dir(a.set), a.seed, a.pairs, cfg)
    elif a.cmd == "evaluate":
        evaluate(D.set_dir(a.set), a.pairs, Path(a.out) if a.out else None, a.voxel)
    else:
        r = run_settings(a.source, a.target, np.loadtxt(a.gt), ["--voxel", str(a.voxel)])
        for name, v in r.items():
            print(
                f"{name:22s} RE {v['re_deg']:8.3f} deg  TE {v['te_m']:7.3f} m  {v['seconds']:6.2f}s  {v['log']}"
            )
        _report({"set": Path(a.source).stem, "settings": summarize([r]), "per_pair": [r]},
                Path(a.out) if a.out else None)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
