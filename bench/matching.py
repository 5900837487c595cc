"""A/B of two detarnet binaries on held-out scan pairs, offline (`detarnet register --json`):
per pair, whether each answer is right and where its time went, the two binaries run one
after the other on each pair (alternating which goes first), so load on the machine falls on
both alike. For changes to the scans-in path (matching budgets, preprocessing):

    python bench/matching.py /tmp/detarnet-before target/release/detarnet --set clouds-outdoor \\
        --model-dir model --model detarnet-outdoor --threads 1 --out bench/results/matching.json

`--set` is a set of `training.scanpairs generate` (raw scans with their motion) in the cache;
`--lidar-pair` adds the real LiDAR pair of `../shared/data/lidar_pair`, both ways. A pair is
right within each `--right DEG,M` (default: the card's `regime.right`, else 5 degrees, 15 cm).

`--http ROUNDS` measures over HTTP instead: a release server of each binary, every pair sent
`/register/clouds` (multipart NPY, the Python client) ROUNDS times, alternating which server
gets it first; prints the p50 of the wall time and the servers' median stage times.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "clients" / "python"))
sys.path.insert(0, str(ROOT / "bench"))
from detarnet_client import Client
from server import Server

from training import datasets, realscans
from training.scanpairs import errors, run
from training.verifier import calibration, tolerances_of

STAGES = ("preprocessing", "inference", "solve", "total")


def scan_pairs(set_name: str | None, lidar_pair: bool, limit: int | None) -> list[tuple]:
    """(name, source points, target points, 4x4 source-to-target motion) for each pair: the
    set's first `limit`, then the real LiDAR pair both ways."""
    out = []
    if set_name:
        for path in sorted(datasets.set_dir(set_name).glob("pair-*.npz"))[:limit]:
            z = np.load(path)
            out.append((path.stem, z["source"], z["target"], z["transform"]))
    if lidar_pair:
        if not (realscans.shared_data_dir() / "lidar_pair").is_dir():
            raise SystemExit(f"--lidar-pair: {realscans.shared_data_dir() / 'lidar_pair'} is absent")
        source, target, motion = realscans.load_lidar_pair()
        out += [
            ("lidar-pair", source, target, motion),
            ("lidar-pair-reversed", target, source, np.linalg.inv(motion)),
        ]
    return out


def register(binary: str, source: Path, target: Path, args: list[str]) -> dict:
    return json.loads(run("register", str(source), str(target), "--json", *args, binary=binary))


def scored(answer: dict, motion: np.ndarray, right: list[tuple[float, float]]) -> dict:
    re, te = errors(motion, np.array(answer["transform"]))
    return {
        "re_deg": re,
        "te_m": te,
        "right": [bool(re < d and te < m) for d, m in right],
        "valid": answer["valid"],
        "confidence": answer["confidence"],
        "num_inliers": answer["num_inliers"],
        "correspondences": answer["scans"]["correspondences"],
        "voxels": [answer["scans"]["source_voxels"], answer["scans"]["target_voxels"]],
        "ms": {s: answer["timing_ms"][s] for s in STAGES},
    }


def card_tolerances(model_dir: Path, model: str | None) -> list[tuple[float, float]]:
    """The tolerances of a right answer the model's card states (`regime.right`); the paper's
    without a model named or a regime."""
    card = json.loads((model_dir / f"{model}.json").read_text()) if model else {}
    return [(r["rotation_deg"], r["translation_m"]) for r in tolerances_of(card)]


def over_http(binaries: dict, pairs: list[tuple], rounds: int, a: argparse.Namespace) -> dict:
    """Each pair to each binary's server `rounds` times, alternating which goes first: the
    p50 wall time and the median stage times per binary."""
    wall: dict[str, list[float]] = {w: [] for w in binaries}
    stages: dict[str, dict[str, list[float]]] = {w: {} for w in binaries}
    with contextlib.ExitStack() as stack:
        clients = {}
        for which, binary in binaries.items():
            server = stack.enter_context(Server(model_dir=a.model_dir, binary=Path(binary)))
            clients[which] = Client(f"http://127.0.0.1:{server.http}", timeout=600)
        for r in range(rounds):
            for i, (_, source, target, _) in enumerate(pairs):
                order = list(binaries) if (r + i) % 2 == 0 else list(binaries)[::-1]
                for which in order:
                    started = time.perf_counter()
                    answer = clients[which].register_clouds(
                        source.astype(np.float32),
                        target.astype(np.float32),
                        voxel_size=a.voxel,
                        model=a.model,
                    )
                    wall[which].append(1e3 * (time.perf_counter() - started))
                    for stage, ms in answer.timing_ms.items():
                        stages[which].setdefault(stage, []).append(ms)
    return {
        w: {
            "p50_ms": float(np.median(wall[w])),
            "median_stage_ms": {k: float(np.median(v)) for k, v in stages[w].items()},
        }
        for w in binaries
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--set")
    ap.add_argument("--lidar-pair", action="store_true")
    ap.add_argument("--pairs", type=int, help="the set's first PAIRS pairs")
    ap.add_argument("--model-dir", type=Path, default=ROOT / "model")
    ap.add_argument("--model")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--voxel", type=float, help="default: the card's")
    ap.add_argument("--right", action="append", default=[], metavar="DEG,M")
    ap.add_argument("--http", type=int, metavar="ROUNDS", help="over HTTP, ROUNDS times a pair")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    right = [tuple(map(float, r.split(","))) for r in a.right] or card_tolerances(a.model_dir, a.model)
    args = ["--threads", str(a.threads), "--model-dir", str(a.model_dir)]
    args += ["--model", a.model] if a.model else []
    args += ["--voxel", str(a.voxel)] if a.voxel else []
    binaries = {"before": a.before, "after": a.after}
    if a.http:
        pairs = scan_pairs(a.set, a.lidar_pair, a.pairs)
        result = over_http(binaries, pairs, a.http, a)
        for which, r in result.items():
            stages = ", ".join(f"{k} {v:.0f}" for k, v in r["median_stage_ms"].items())
            print(f"{which:6s} p50 {r['p50_ms']:.0f} ms; median ms {stages}")
        print(f"after/before p50 {result['after']['p50_ms'] / result['before']['p50_ms']:.3f}")
        if a.out:
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(
                json.dumps({"binaries": binaries, "http_rounds": a.http, **result}, indent=1) + "\n"
            )
        return 0
    rows = []
    files = Path(tempfile.mkdtemp(prefix="detarnet-matching-"))
    for i, (name, source, target, motion) in enumerate(scan_pairs(a.set, a.lidar_pair, a.pairs)):
        src, tgt = files / f"{name}-source.npy", files / f"{name}-target.npy"
        np.save(src, source.astype(np.float32))
        np.save(tgt, target.astype(np.float32))
        order = list(binaries) if i % 2 == 0 else list(binaries)[::-1]
        row = {"pair": name}
        for which in order:
            row[which] = scored(register(binaries[which], src, tgt, args), motion, right)
        rows.append(row)
        print(
            name,
            *(f"{w}: {'+'.join('ok' if r else '--' for r in row[w]['right'])} "
              f"{row[w]['ms']['preprocessing']:.0f}/{row[w]['ms']['total']:.0f} ms" for w in binaries),
            flush=True,
        )  # fmt: skip
    if not rows:
        raise SystemExit("no pairs: name --set and/or --lidar-pair")
    summary = {}
    for which in binaries:
        summary[which] = {
            "right": [sum(r[which]["right"][k] for r in rows) for k in range(len(right))],
            "valid_and_right": sum(r[which]["valid"] and r[which]["right"][0] for r in rows),
            "valid_and_wrong": sum(r[which]["valid"] and not r[which]["right"][0] for r in rows),
            # Against the first tolerance, the one a card's verifier is for.
            "ece": calibration(
                np.array([r[which]["confidence"] for r in rows]),
                np.array([r[which]["right"][0] for r in rows]),
            )["ece"],
            "median_ms": {s: float(np.median([r[which]["ms"][s] for r in rows])) for s in STAGES},
        }
    changed = sum(r["before"]["right"] != r["after"]["right"] for r in rows)
    print(f"{len(rows)} pairs, right within {right}; pairs whose success changes: {changed}")
    for which, s in summary.items():
        print(f"{which:6s} right {s['right']} valid&right {s['valid_and_right']} valid&wrong {s['valid_and_wrong']} "
              f"ECE {s['ece']:.3f} "
              f"median ms {', '.join(f'{k} {v:.0f}' for k, v in s['median_ms'].items())}")  # fmt: skip
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        result = {
            "binaries": binaries,
            "args": args,
            "right_within": right,
            "summary": summary,
            "pairs": rows,
        }
        a.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
