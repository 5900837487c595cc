"""DetarNet vs Open3D RANSAC vs FGR on the same pairs, with the paper's metrics and time per pair.

    python -m training.evaluate --set val --onnx model/detarnet-indoor.onnx --out eval.json --plot r.png

The network is run the way serving runs it (the shipped ONNX file under onnxruntime, then the
weighted SVD), or from a training checkpoint. RANSAC is the expensive baseline (up to 50000
iterations a pair), so `--baseline-pairs` bounds how many pairs the baselines see; the model is
always scored on those same pairs too, so the comparison is like for like, and `--every` spreads
them over a set's rooms. Every method is also scored by pair kind (frame pairs, fragment pairs),
the split of the published real-data figures. The baselines run with the settings their papers use
(`OPEN3D_SETTINGS`); `bench/peers.py` runs them through the same `open3d_pair`.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import time
from pathlib import Path

import numpy as np
import torch

from training import datasets, metrics, realscans
from training import features as F
from training.consensus import consensus_or, fit
from training.datasets import load_sets
from training.export import load_checkpoint
from training.graph import OnnxNetwork
from training.model import register

INLIER_BINS = [0.0, 0.025, 0.05, 0.10, 0.20, 0.40, 1.01]
# `kind` of a pair in the shards (features.Pair): the published real-data figures are per kind.
KINDS = {0: "frame pairs", 1: "fragment pairs"}
# Pairs below this share of true inliers are reported apart: where a ranking is needed most.
LOW_INLIER_RATIO = 0.05


def write_real_sets(min_overlap: float = 0.3) -> list[str]:
    """The shared real scans as indoor-scale evaluation sets `real-bunny` (the pairs of at least
    `min_overlap`), `real-bunny-all` (all 45, the verdict's real pairs: most wrong answers come
    from the pairs that barely overlap) and `real-lidar`.

    FPFH and labels come from the scans at their own scale (bunny 3 mm voxels, LiDAR 30 cm, with
    2-voxel inlier labels); the coordinates are then scaled by 0.05 / voxel, so the indoor model
    sees geometry of the size it was trained on and every indoor threshold (recall's 15 cm,
    RANSAC's 0.1 m) means the same number of voxels. Rotation errors are scale-free.
    """
    made = []
    bunny = realscans.load_bunny_pairs(min_overlap=0.0)
    scans = [
        ("real-bunny", 0.003, [pair for pair in bunny if pair[4] >= min_overlap]),
        ("real-bunny-all", 0.003, bunny),
    ]
    src, tgt, t_tgt_src = realscans.load_lidar_pair()
    scans.append(("real-lidar", 0.3, [("lidar", src, tgt, t_tgt_src, None)]))
    for name, voxel, pairs in scans:
        real = [F.real_pair(s, t, tr, voxel=voxel, seed=i) for i, (_, s, t, tr, _) in enumerate(pairs)]
        for p in real:
            p.correspondences *= 0.05 / voxel
            p.translation *= 0.05 / voxel
        datasets.write_shard(datasets.shard_path(datasets.set_dir(name), 0), datasets.stack_pairs(real))
        made.append(
            f"{name}: {len(real)} pairs, median inlier ratio {np.median([p.inlier_ratio for p in real]):.3f}"
        )
    made.append(write_real_lidar_outdoor(src, tgt, t_tgt_src))
    return made


def write_real_lidar_outdoor(src: np.ndarray, tgt: np.ndarray, t_tgt_src: np.ndarray, draws: int = 8) -> str:
    """The shared LiDAR pair at its own scale, for an outdoor model: `real-lidar-outdoor`, the
    outdoor protocol (30 cm voxels, 0.6 m labels, metres), both directions, `draws` seeded draws
    of the 2560 source points each, so one pair gives a spread rather than a single 0 or 1."""
    v = F.OUTDOOR["voxel"]
    fs, ft = F.compute_features(src, v), F.compute_features(tgt, v)
    back = np.linalg.inv(t_tgt_src)
    real = [
        F.make_pair(a, b, tr[:3, :3], tr[:3, 3], np.random.default_rng(seed), inlier=F.OUTDOOR["inlier"])
        for seed in range(draws)
        for a, b, tr in ((fs, ft, t_tgt_src), (ft, fs, back))
    ]
    name = "real-lidar-outdoor"
    datasets.write_shard(datasets.shard_path(datasets.set_dir(name), 0), datasets.stack_pairs(real))
    return f"{name}: {len(real)} pairs, median inlier ratio {np.median([p.inlier_ratio for p in real]):.3f}"


ESTIMATORS = ("consensus", "network")
# What the consensus ranks by (`--logits`): the network's logits, or in their place standard
# normal noise (seeded by the pair's index: what the estimator achieves with no classifier at
# all) or the true labels as logits of +-5 (with a perfect one). The gaps are the classifier's
# worth to the estimator, and the headroom left.
LOGIT_SOURCES = ("net", "noise", "labels")


def replaced_logits(source: str, index: int, logits: np.ndarray, labels: np.ndarray | None) -> np.ndarray:
    """The logits the consensus ranks by for `source` (LOGIT_SOURCES), for pair `index`.
    `noiseK` (K = 1, 2, ...) is noise of another seed: which pairs move between `noise` and it
    is the noise of the set's figures."""
    if source.startswith("noise"):
        seed = int(source[len("noise") :] or 0)
        rng = np.random.default_rng(index if seed == 0 else [seed, index])
        return rng.normal(size=len(logits)).astype(np.float32)
    if source == "labels":
        return np.where(labels > 0, 5.0, -5.0).astype(np.float32)
    return logits


def network_outputs(net, corr: np.ndarray, centering: str) -> list[dict]:
    """The network on each pair, one at a time as a client sends them: the paper's estimate
    (rotation, translation), the logits, and the seconds it took. Every estimator and every
    replacement of the logits is scored from these, so the network runs once per pair."""
    outputs = []
    with torch.no_grad():
        for pair in corr:
            start = time.perf_counter()
            out = register(net, torch.from_numpy(pair)[None], centering)
            outputs.append(
                {
                    "rotation": out["rotation"][0].numpy(),
                    "translation": out["translation"][0].numpy(),
                    "logits": out["logits"][0].numpy(),
                    "seconds": time.perf_counter() - start,
                }
            )
    return outputs


def estimate(
    outputs: list[dict],
    corr: np.ndarray,
    estimator: str,
    threshold: float,
    logits_from: str = "net",
    labels: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Rotation, translation and median seconds per pair (the network's and the estimator's).

    `estimator` is the service's: "network" (the paper's translation and weighted SVD) or
    "consensus" (its default, `training/consensus.py`, with the network's answer where it finds
    none), ranking by `logits_from` (LOGIT_SOURCES; `labels` needed for "labels").
    """
    rs, ts, times = [], [], []
    for i, (pair, out) in enumerate(zip(corr, outputs, strict=True)):
        start = time.perf_counter()
        r, t = out["rotation"], out["translation"]
        if estimator == "consensus":
            label = None if labels is None else labels[i]
            logits = replaced_logits(logits_from, i, out["logits"], label)
            r, t = consensus_or(pair, logits, threshold, r, t)
        times.append(out["seconds"] + time.perf_counter() - start)
        rs.append(r)
        ts.append(t)
    return np.array(rs), np.array(ts), float(np.median(times))


def run_network(
    net, corr: np.ndarray, centering: str, estimator: str, threshold: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """The network then `estimator` on each pair, as a client would send them (`estimate`)."""
    return estimate(network_outputs(net, corr, centering), corr, estimator, threshold)


def labelled_inlier_fit(corr: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Kabsch on each pair's labelled inliers: the ceiling of any estimator that fits a subset of
    the correspondences, since no subset is cleaner. A pair whose inliers do not fix a motion
    (fewer than 3, or collinear) gets the identity, which fails unless the motion is one.
    """
    rs, ts = [], []
    for pair, label in zip(corr.astype(np.float64), labels > 0, strict=True):
        found = fit(pair[label, :3], pair[label, 3:]) if label.sum() >= 3 else None
        r, t = found if found is not None else (np.eye(3), np.zeros(3))
        rs.append(r)
        ts.append(t)
    return np.array(rs), np.array(ts), 0.0


# The baselines' settings; `_cached_open3d_pair` keys its answers by them, so a change here is
# recomputed rather than read back.
OPEN3D_SETTINGS = {
    "ransac": {"ransac_n": 3, "max_iteration": 50000, "confidence": 0.999},
    # FGR as its paper runs it: graduated non-convexity down to the threshold, in metres. Open3D's
    # Python defaults are decrease_mu=False (the kernel never narrows from the cloud's scale) and
    # use_absolute_scale=False (the threshold is a fraction of the clouds' size, not metres), which
    # undo the method (docs/experiments/2026-12-16-indoor-0.2.0.md, "The FGR baseline, corrected").
    "fgr": {"use_absolute_scale": True, "decrease_mu": True},
}


def open3d_pair(method: str, pair: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray, float]:
    """One pair through Open3D's RANSAC or FGR on correspondences: rotation, translation, seconds."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    settings = OPEN3D_SETTINGS[method]
    pair = pair.astype(np.float64)
    index = o3d.utility.Vector2iVector(np.repeat(np.arange(len(pair))[:, None], 2, 1))
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pair[:, :3]))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pair[:, 3:]))
    start = time.perf_counter()
    if method == "ransac":
        result = reg.registration_ransac_based_on_correspondence(
            src,
            dst,
            index,
            threshold,
            reg.TransformationEstimationPointToPoint(False),
            settings["ransac_n"],
            [],
            reg.RANSACConvergenceCriteria(settings["max_iteration"], settings["confidence"]),
        )
    else:
        option = reg.FastGlobalRegistrationOption(maximum_correspondence_distance=threshold, **settings)
        result = reg.registration_fgr_based_on_correspondence(src, dst, index, option)
    seconds = time.perf_counter() - start
    return result.transformation[:3, :3], result.transformation[:3, 3], seconds


def _cached_open3d_pair(method: str, pair: np.ndarray, threshold: float, path: Path) -> dict:
    """`open3d_pair`, remembered in `path` (keyed by the pair's bytes and the method's settings) so
    long runs resume."""
    settings = json.dumps([method, threshold, OPEN3D_SETTINGS[method]], sort_keys=True).encode()
    digest = hashlib.sha256(pair.tobytes() + settings).hexdigest()
    if path.exists():
        cached = json.loads(path.read_text())
        if cached["sha256"] == digest:
            return cached
    r, t, seconds = open3d_pair(method, pair, threshold)
    answer = {"sha256": digest, "rotation": r.tolist(), "translation": t.tolist(), "seconds": seconds}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(answer))
    tmp.replace(path)
    return answer


def run_open3d(
    method: str, corr: np.ndarray, threshold: float, set_name: str
) -> tuple[np.ndarray, np.ndarray, float]:
    """Every pair of `corr` through `open3d_pair`.

    RANSAC at 50000 iterations takes tens of seconds a pair here (Open3D already runs it on both
    cores), so each pair's answer is kept under `$DETARNET_CACHE/baselines/<set>/<method>-<threshold>/`
    as soon as it is known: a stopped run resumes where it was, and a later evaluation of the same
    pairs reuses it (the seconds are then those of the run that computed it).
    """
    folder = datasets.cache_dir() / "baselines" / set_name / f"{method}-{threshold:g}"
    answers = [
        _cached_open3d_pair(method, pair, threshold, folder / f"{i:05d}.json") for i, pair in enumerate(corr)
    ]
    rs = np.array([a["rotation"] for a in answers])
    ts = np.array([a["translation"] for a in answers])
    return rs, ts, float(np.median([a["seconds"] for a in answers]))


def robustness_plot(results: dict, inlier_ratio: np.ndarray, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    centres = np.arange(len(INLIER_BINS) - 1)
    labels = [f"{100 * a:g}-{100 * b:g}%" for a, b in itertools.pairwise(INLIER_BINS)]
    which = np.digitize(inlier_ratio, INLIER_BINS) - 1
    for name, res in results.items():
        re, te = np.asarray(res["re"]), np.asarray(res["te"])
        med_re = [np.median(re[which == b]) if (which == b).any() else np.nan for b in centres]
        med_te = [np.median(te[which == b]) if (which == b).any() else np.nan for b in centres]
        rec = [
            np.mean((re[which == b] < 5) & (te[which == b] < 0.15)) if (which == b).any() else np.nan
            for b in centres
        ]
        for ax, v in zip(axes, (med_re, med_te, rec), strict=True):
            ax.plot(centres, v, marker="o", label=name)
    for ax, title in zip(axes, ("median RE (deg)", "median TE (m)", "recall (5 deg, 15 cm)"), strict=True):
        ax.set_xticks(centres, labels, rotation=30)
        ax.set_xlabel("ground-truth inlier ratio")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].set_yscale("log")
    axes[1].set_yscale("log")
    counts = np.bincount(which, minlength=len(centres))[: len(centres)]
    axes[2].legend(title="pairs per bin: " + ", ".join(map(str, counts)), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def paired_rows(outcomes: dict[str, np.ndarray]) -> dict:
    """The consensus with the network's logits against each replacement (noise seeds, labels),
    and the first noise seed against the others, from each method's per-pair successes: the
    pairs that move with no classifier at all are the noise a lead over noise has to exceed."""
    net = "detarnet-consensus"
    rows = [k for k in outcomes if k.startswith(f"{net}, ") and k.endswith(" logits")]
    noise = [k for k in rows if k.startswith(f"{net}, noise")]
    out = {
        f"net vs {k[len(net) + 2 : -len(' logits')]}": metrics.paired_outcomes(outcomes[net], outcomes[k])
        for k in rows
    }
    for k in noise[1:]:
        first, other = (n[len(net) + 2 : -len(" logits")] for n in (noise[0], k))
        out[f"{first} vs {other}"] = metrics.paired_outcomes(outcomes[noise[0]], outcomes[k])
    return out


def pooled(paths: list[Path]) -> dict:
    """Earlier runs' `--out` files (disjoint held-out sets) as one: per method the recall over all
    their pairs, and the paired rows over them; only methods every file has."""
    files = [json.loads(p.read_text()) for p in paths]
    runs = [f["outcomes"] for f in files]
    names = [k for k in runs[0] if all(k in r for r in runs)]
    outcomes = {k: np.array([c == "1" for r in runs for c in r[k]]) for k in names}
    return {
        "sets": [f["set"] for f in files],
        "recall": {k: float(v.mean()) for k, v in outcomes.items()},
        "pairs": len(next(iter(outcomes.values()))),
        "paired": paired_rows(outcomes),
    }


def print_paired(paired: dict) -> None:
    for name, p in paired.items():
        print(
            f"{name}: {p['only_first']} pairs only the first registers, {p['only_second']} only the "
            f"second (sign test p = {p['sign_test_p']:.3f})"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--set", default="val", help="shard set under $DETARNET_CACHE/data")
    ap.add_argument(
        "--make-real-sets",
        action="store_true",
        help="write real-bunny, real-bunny-all, real-lidar and real-lidar-outdoor first",
    )
    ap.add_argument(
        "--pool",
        help="comma-separated --out files of earlier runs on disjoint sets: their recall and paired "
        "rows over all their pairs, nothing run",
    )
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--onnx", type=Path)
    src.add_argument("--checkpoint", type=Path)
    ap.add_argument("--pairs", type=int, default=512)
    ap.add_argument(
        "--every",
        type=int,
        default=1,
        help="score every k-th of the first --pairs pairs: a spread over a set's rooms (each shard is "
        "one room) for a baseline too slow to run on all of them",
    )
    ap.add_argument("--baseline-pairs", type=int, default=100, help="pairs given to RANSAC and FGR (0: none)")
    ap.add_argument(
        "--baselines",
        default="ransac,fgr",
        help="which baselines run on the baseline pairs (RANSAC at 50000 iterations can take tens of "
        "seconds a pair here, so it may be scored once on a few pairs and FGR on many)",
    )
    ap.add_argument(
        "--threshold", type=float, default=0.1, help="inlier distance (m) of RANSAC, FGR and consensus"
    )
    ap.add_argument(
        "--logits",
        default="net",
        help="comma-separated sources the consensus ranks by, each scored as its own row: net (the "
        "network's logits), noise (or noise1, noise2, ...: other seeds), labels (LOGIT_SOURCES)",
    )
    ap.add_argument(
        "--recall-te",
        type=float,
        action="append",
        default=[],
        metavar="M",
        help="also the recall at (5 deg, M metres), as `recall_te_<M>` (repeatable; outdoor: 0.6)",
    )
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, help="metrics JSON")
    ap.add_argument("--plot", type=Path, help="robustness PNG")
    args = ap.parse_args()
    if args.pool:
        pool = pooled([Path(p) for p in args.pool.split(",")])
        print(f"{pool['pairs']} pairs of {', '.join(pool['sets'])}")
        for name, recall in pool["recall"].items():
            print(f"{name:28s} recall {recall:.3f}")
        print_paired(pool["paired"])
        return
    if not (args.onnx or args.checkpoint):
        ap.error("one of --onnx, --checkpoint (or --pool) is required")
    torch.set_num_threads(args.threads)

    if args.make_real_sets:
        print("\n".join(write_real_sets()))
    data = {k: v[:: args.every] for k, v in load_sets([args.set], limit=args.pairs).items()}
    if args.onnx:
        net = OnnxNetwork(args.onnx, args.threads)
        centering = json.loads(args.onnx.with_suffix(".json").read_text())["input_centering"]
    else:
        net, ckpt = load_checkpoint(args.checkpoint)
        net.eval()
        centering = ckpt["train_config"]["input_centering"]
    corr = data["correspondences"]
    inlier_ratio = data["labels"].mean(1)

    def score(r, t, seconds, idx):
        re = metrics.rotation_error_deg(data["rotation"][idx], r)
        te = metrics.translation_error(data["translation"][idx], t)
        kind = data["kind"][idx]
        return {
            **metrics.summarize(re, te),
            **{f"recall_te_{m:g}": float(metrics.registered(re, te, m).mean()) for m in args.recall_te},
            "seconds_per_pair": seconds,
            "by_kind": {
                name: metrics.summarize(re[kind == k], te[kind == k])
                for k, name in KINDS.items()
                if (kind == k).any()
            },
            "by_inlier_ratio": {
                name: metrics.summarize(re[part], te[part])
                for name, part in (
                    (f"under {LOW_INLIER_RATIO:.0%}", inlier_ratio[idx] < LOW_INLIER_RATIO),
                    (f"{LOW_INLIER_RATIO:.0%} and over", inlier_ratio[idx] >= LOW_INLIER_RATIO),
                )
                if part.any()
            },
            "re": re.tolist(),
            "te": te.tolist(),
        }

    everything = np.arange(len(corr))
    outputs = network_outputs(net, corr, centering)
    results = {
        f"detarnet-{e}": score(*estimate(outputs, corr, e, args.threshold), everything) for e in ESTIMATORS
    }
    for source in args.logits.split(","):
        if source not in LOGIT_SOURCES and not (source.startswith("noise") and source[5:].isdigit()):
            ap.error(f"--logits: {source!r} is not one of {LOGIT_SOURCES}")
        if source != "net":
            run = estimate(outputs, corr, "consensus", args.threshold, source, data["labels"])
            results[f"detarnet-consensus, {source} logits"] = score(*run, everything)
    identity = (np.repeat(np.eye(3)[None], len(corr), 0), np.zeros((len(corr), 3)), 0.0)
    results["identity transform"] = score(*identity, everything)
    results["oracle: labelled inliers"] = score(*labelled_inlier_fit(corr, data["labels"]), everything)
    subset = everything[: args.baseline_pairs]
    if len(subset):
        for e in ESTIMATORS:
            if len(subset) == len(everything):  # the same pairs: nothing new to run
                results[f"detarnet-{e} (baseline pairs)"] = results[f"detarnet-{e}"]
                continue
            run = estimate(outputs[: len(subset)], corr[subset], e, args.threshold)
            results[f"detarnet-{e} (baseline pairs)"] = score(*run, subset)
        for method in args.baselines.split(","):
            results[method] = score(*run_open3d(method, corr[subset], args.threshold, args.set), subset)

    paired = paired_rows({k: metrics.registered(r["re"], r["te"]) for k, r in results.items()})
    logits, low = np.stack([out["logits"] for out in outputs]), inlier_ratio < LOW_INLIER_RATIO
    ranking = {"all pairs": metrics.ranking_quality(logits, data["labels"])}
    if low.any():
        ranking[f"under {LOW_INLIER_RATIO:.0%}"] = metrics.ranking_quality(logits[low], data["labels"][low])
    header = f"{'method':28s} {'pairs':>5s} {'recall':>7s} {'MRE':>7s} {'MTE':>7s} {'medRE':>7s} {'medTE':>7s} {'mAP':>6s} {'s/pair':>8s}"
    print(header)
    for name, r in results.items():
        print(
            f"{name:28s} {r['pairs']:5d} {r['recall']:7.3f} {r['mre_deg']:7.2f} {r['mte_m']:7.3f} "
            f"{r['median_re_deg']:7.2f} {r['median_te_m']:7.3f} {r['map']:6.1f} {r['seconds_per_pair']:8.4f}"
        )
    for m in args.recall_te:
        print(
            f"recall at (5 deg, {m:g} m): "
            + ", ".join(f"{k} {r[f'recall_te_{m:g}']:.3f}" for k, r in results.items())
        )
    for name, r in results.items():
        print(
            f"{name:28s} "
            + "  ".join(
                f"{part}: {k['pairs']} pairs, recall {k['recall']:.3f}, mAP {k['map']:.1f}"
                for part, k in [*r["by_kind"].items(), *r["by_inlier_ratio"].items()]
            )
        )
    for part, q in ranking.items():
        print(f"the network's ranking, {part}: " + ", ".join(f"{k} {v:.3f}" for k, v in q.items()))
    print_paired(paired)
    full_set = [f"detarnet-{e}" for e in ESTIMATORS] + [
        k
        for k in results
        if k.startswith("detarnet-consensus, ") or k in ("identity transform", "oracle: labelled inliers")
    ]
    if args.plot:
        # Like for like: with baselines, every curve is over the baseline pairs.
        shown = {k: v for k, v in results.items() if k not in full_set} if len(subset) else results
        robustness_plot(shown, inlier_ratio[subset] if len(subset) else inlier_ratio, args.plot)
    if args.out:
        summary = {
            "set": args.set,
            "inlier_ratio_median": float(np.median(inlier_ratio)),
            "methods": {k: {m: v for m, v in r.items() if m not in ("re", "te")} for k, r in results.items()},
            "paired": paired,
            "ranking": ranking,
            # per method, pair by pair: 1 where it registers the pair (for comparisons across runs)
            "outcomes": {
                k: "".join("1" if ok else "0" for ok in metrics.registered(r["re"], r["te"]))
                for k, r in results.items()
            },
        }
        args.out.write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
