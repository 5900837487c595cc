"""The service against its peers on the same validation pairs: time per pair and accuracy.

    PYTHONPATH=. ~/.cache/detarnet/venv/bin/python bench/peers.py --pairs 100 --ransac-pairs 32

Methods (one pair at a time, as a client sends them; each timed on its own, nothing else running):
  service-http    the release server, POST /register JSON over loopback, asking for the --onnx
                  model by its card name (body pre-encoded; the time is request to last byte
                  of the response)
  onnxruntime-py  the shipped ONNX under Python onnxruntime + the service's default consensus
                  estimator (training.evaluate, training/consensus.py)
  onnxruntime-py-network  the same with the paper's estimator (network t, weighted SVD)
  torch-eager     the same architecture in PyTorch eager, RANDOM weights (no torch weights are
                  committed) and the paper's estimator: its time is comparable, its accuracy is
                  not, so it is not scored
  ransac          Open3D RANSAC on the correspondences, 50000 iterations, 0.999, 0.1 m
  fgr             Open3D FGR on the correspondences, 0.1 m
  kabsch-all      plain Kabsch over all correspondences with equal weights (numpy): the floor
RANSAC sees only the first --ransac-pairs pairs, and stops early after --ransac-budget-s; every
method is also scored on the pairs RANSAC finished ("ransac_subset"), the like-for-like comparison.

On raw scans (`--scans SET` of `training.scanpairs generate`, `--lidar-pair` for the real pair of
`../shared/data/lidar_pair` both ways), each pair in turn:
  service-http    the release server, POST /register/clouds (multipart NPY through the Python
                  client), the --model's card giving voxel, threshold and tolerances; every pair,
                  then KISS-Matcher on every pair
  kiss-matcher    KISS-Matcher (PyPI) on the same float32 points at the card's voxel size,
                  its whole pipeline (voxel grid, FPFH, matching, GNC) timed in the call

    PYTHONPATH=. ~/.cache/detarnet/venv/bin/python bench/peers.py --scans clouds-outdoor --lidar-pair \
        --model detarnet-outdoor --out bench/results/peers-outdoor.json
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import http.client
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from training import metrics
from training.datasets import load_sets
from training.evaluate import open3d_pair, run_network
from training.graph import OnnxNetwork
from training.model import DetarNet, ModelConfig
from training.scanpairs import errors

sys.path.insert(0, str(Path(__file__).resolve().parent))
from matching import card_tolerances, scan_pairs
from server import ROOT, Server

SERVER_TIMING: dict[str, list[float]] = {}  # the service's own timing_ms per stage, per pair


def run_service(corr: np.ndarray, model: str) -> tuple[np.ndarray, np.ndarray, list[float]]:
    rs, ts, times = [], [], []
    with Server() as server:
        conn = http.client.HTTPConnection("127.0.0.1", server.http, timeout=120)
        for pair in corr:
            body = json.dumps({"correspondences": pair.tolist(), "model": model}).encode()
            start = time.perf_counter()
            conn.request("POST", "/register", body=body, headers={"Content-Type": "application/json"})
            resp = conn.getresponse()
            data = resp.read()
            times.append(time.perf_counter() - start)
            if resp.status != 200:
                raise RuntimeError(f"service answered {resp.status}: {data[:200]!r}")
            answer = json.loads(data)
            for stage, ms in answer["timing_ms"].items():
                SERVER_TIMING.setdefault(stage, []).append(ms)
            rs.append(answer["rotation"])
            ts.append(answer["translation"])
    return np.array(rs), np.array(ts), times


def run_open3d(
    method: str, corr: np.ndarray, threshold: float, budget_s: float = float("inf")
) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Open3D pair by pair, timed now (no cached answers), until `budget_s` is spent (at least one
    pair): RANSAC takes seconds a pair."""
    rs, ts, times = [], [], []
    start = time.perf_counter()
    for pair in corr:
        r, t, seconds = open3d_pair(method, pair, threshold)
        rs.append(r)
        ts.append(t)
        times.append(seconds)
        if time.perf_counter() - start > budget_s:
            break
    return np.array(rs), np.array(ts), times


def kabsch_all(corr: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[float]]:
    rs, ts, times = [], [], []
    for pair in corr.astype(np.float64):
        start = time.perf_counter()
        x, y = pair[:, :3], pair[:, 3:]
        mx, my = x.mean(0), y.mean(0)
        u, _, vt = np.linalg.svd((y - my).T @ (x - mx))
        r = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
        times.append(time.perf_counter() - start)
        rs.append(r)
        ts.append(my - r @ mx)
    return np.array(rs), np.array(ts), times


def scans_main(args) -> None:
    """The service's scans-in route against KISS-Matcher on the same raw scans."""
    import kiss_matcher

    sys.path.insert(0, str(ROOT / "clients" / "python"))
    from detarnet_client import Client

    card = json.loads((ROOT / "model" / f"{args.model}.json").read_text())
    voxel, right = card["voxel_size_m"], card_tolerances(ROOT / "model", args.model)
    scans = [
        (name, s.astype(np.float32), t.astype(np.float32), m)
        for name, s, t, m in scan_pairs(args.scans, args.lidar_pair, args.pairs)
    ]
    # Each method over every pair in turn, so that neither runs beside the other's threads
    # (KISS-Matcher's stay busy a while after a call).
    found: dict[str, list] = {"service-http": [], "kiss-matcher": []}
    with Server() as server:  # its default threads: all the cores
        client = Client(f"http://127.0.0.1:{server.http}", timeout=120)
        client.register_clouds(scans[0][1], scans[0][2], model=args.model)  # warm-up
        for _, source, target, _ in scans:
            start = time.perf_counter()
            answer = client.register_clouds(source, target, model=args.model)
            found["service-http"].append((answer.transformation, time.perf_counter() - start, answer.valid))
    for _, source, target, _ in scans:
        matcher = kiss_matcher.KISSMatcher(kiss_matcher.KISSMatcherConfig(voxel))
        start = time.perf_counter()
        solution = matcher.estimate(source, target)
        seconds = time.perf_counter() - start
        kiss = np.eye(4)
        kiss[:3, :3], kiss[:3, 3] = np.array(solution.rotation), np.array(solution.translation).ravel()
        found["kiss-matcher"].append((kiss, seconds, bool(solution.valid)))
    rows = []
    for i, (name, source, target, motion) in enumerate(scans):
        row = {"pair": name, "points": [len(source), len(target)]}
        for method, answers in found.items():
            transform, seconds, valid = answers[i]
            re, te = errors(motion, transform)
            ok = [bool(re < d and te < m) for d, m in right]
            row[method] = {"re_deg": re, "te_m": te, "right": ok, "valid": valid, "seconds": seconds}
        rows.append(row)
        print(name, *(f"{m}: {'+'.join('ok' if r else '--' for r in row[m]['right'])} "
                      f"{1e3 * row[m]['seconds']:.0f} ms" for m in found), flush=True)  # fmt: skip
    results = {}
    for method in ("service-http", "kiss-matcher"):
        results[method] = {
            "right": [sum(r[method]["right"][k] for r in rows) for k in range(len(right))],
            "valid_and_wrong": sum(r[method]["valid"] and not r[method]["right"][0] for r in rows),
            "ms_per_pair_median": 1e3 * float(np.median([r[method]["seconds"] for r in rows])),
        }
        print(method, results[method])
    out = {"meta": {"scans": args.scans, "lidar_pair": args.lidar_pair, "model": args.model,
                    "right_within": right, "threads": args.threads, "pairs": len(rows)},
           "methods": results, "per_pair": rows}  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--set", default="val4")
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--ransac-pairs", type=int, default=32)
    ap.add_argument("--ransac-budget-s", type=float, default=240.0, help="RANSAC stops after this")
    ap.add_argument("--eager-pairs", type=int, default=32, help="pairs timed in torch eager")
    ap.add_argument("--onnx", type=Path, default=ROOT / "model" / "detarnet-indoor.onnx")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--threshold", type=float, default=0.1, help="RANSAC / FGR / consensus inlier distance (m)"
    )
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "peers.json")
    ap.add_argument("--scans", help="raw scan pairs of this cached set instead of --set's correspondences")
    ap.add_argument(
        "--lidar-pair", action="store_true", help="with the scans: the real LiDAR pair, both ways"
    )
    ap.add_argument("--model", default="detarnet-outdoor", help="with the scans: the model (card) to ask for")
    args = ap.parse_args()
    if args.scans or args.lidar_pair:
        return scans_main(args)
    torch.set_num_threads(args.threads)

    data = load_sets([args.set], limit=args.pairs)
    corr = data["correspondences"]
    card = json.loads(args.onnx.with_suffix(".json").read_text())
    centering = card["input_centering"]
    eager = DetarNet(ModelConfig(**card["model_config"])).eval()
    onnx = OnnxNetwork(args.onnx, args.threads)
    ransac_pairs = min(args.ransac_pairs, len(corr))

    def timed(fn):
        """Wrap (r, t, median seconds) helpers so every method yields (r, t, seconds per pair)."""
        r, t, seconds = fn()
        return r, t, seconds if isinstance(seconds, list) else [seconds]

    methods = {  # RANSAC first: the pairs it finishes within its budget are the common subset
        "ransac": (
            lambda: run_open3d("ransac", corr[:ransac_pairs], args.threshold, args.ransac_budget_s),
            True,
        ),
        "service-http": (lambda: run_service(corr, card["name"]), True),
        "onnxruntime-py": (lambda: run_network(onnx, corr, centering, "consensus", args.threshold), True),
        "onnxruntime-py-network": (
            lambda: run_network(onnx, corr, centering, "network", args.threshold),
            True,
        ),
        "torch-eager": (
            lambda: run_network(eager, corr[: args.eager_pairs], centering, "network", args.threshold),
            False,
        ),
        "fgr": (lambda: run_open3d("fgr", corr, args.threshold), True),
        "kabsch-all": (lambda: kabsch_all(corr), True),
    }
    results = {}
    for name, (fn, scored) in methods.items():
        load = os.getloadavg()[0]
        r, t, seconds = timed(fn)
        n = len(r)
        if name == "ransac":
            ransac_pairs = n
        entry = {"pairs": n, "ms_per_pair_median": 1e3 * float(np.median(seconds)), "loadavg_1m": load}
        if scored:
            re = metrics.rotation_error_deg(data["rotation"][:n], r)
            te = metrics.translation_error(data["translation"][:n], t)
            entry["all"] = metrics.summarize(re, te)
            entry["ransac_subset"] = metrics.summarize(re[:ransac_pairs], te[:ransac_pairs])
        if name == "service-http":
            entry["server_timing_ms_median"] = {k: float(np.median(v)) for k, v in SERVER_TIMING.items()}
        results[name] = entry
        acc = entry.get("ransac_subset", {})
        print(
            f"{name:15s} pairs={n:<4d} {entry['ms_per_pair_median']:9.2f} ms/pair  "
            f"recall(subset)={acc.get('recall', float('nan')):.3f} "
            f"MRE={acc.get('mre_deg', float('nan')):.2f} MTE={acc.get('mte_m', float('nan')):.3f}  "
            f"load {load:.1f}",
            flush=True,
        )
    out = {
        "meta": {
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "set": args.set,
            "ransac_pairs": ransac_pairs,
            "onnx": str(args.onnx.relative_to(ROOT)) if args.onnx.is_relative_to(ROOT) else str(args.onnx),
            "onnx_sha256": hashlib.sha256(args.onnx.read_bytes()).hexdigest(),
            "model_training": card.get("training"),
            "threads": args.threads,
            "training_done": Path("/tmp/training-done").exists(),
            "inlier_ratio_median": float(np.median(data["labels"].mean(1))),
        },
        "methods": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
