"""The verifier: how far to trust an answer. Trains, calibrates and reports it, and writes it into
a model card, where the service reads it (`src/core/verdict.rs`; docs/design.md#verdict).

    python -m training.verifier --onnx model/detarnet-indoor-small.onnx \\
        --val verify-val-fragments,verify-val-gaps,verify-val-adjacent \\
        --test hard-fragments,hard-gap25,hard-gap50,hard-gap100,paper-test \\
        --card model/detarnet-indoor-small.json --out training/results/verifier

Each pair is answered as the service answers it (the network under onnxruntime, then the
consensus twin, `training/consensus.py`), and the answer's evidence (`consensus.evidence`) is
turned into features (`features`, the twin of `verdict::features`). A logistic regression on
the validation sets' features predicts whether the answer is right (within the card's
tolerance of the true motion); the operating point `min_confidence` is the lowest confidence at
which, on the validation sets, at most `--gross-target` of the valid answers are grossly wrong;
each validation set judged by the verifier fitted on the others (`leave_one_set_out`) shows
whether that target holds on a set the fit did not see.
The held-out sets then report calibration (ECE, a reliability diagram each; beside it the ECE a
perfectly calibrated verifier would show on as many answers by chance, `calibrated_ece`) and the
valid answers' precision and recall, each set, their low-inlier pairs and all of them pooled, for
the network's logits and, beside them, noise logits and the true labels as logits, ranked by the
same consensus and judged by the same verifier. Answers
are cached per set and logits source under $DETARNET_CACHE/verifier/. `--without FEATURE`
fits and reports the same verifier without one feature: what that evidence adds.

`--scans` does the same for `/register/clouds` (the card's `scans_verifier`): the sets are raw
scan pairs (`training.scanpairs generate`), each answered as that route answers it
(`scan_answers`), and the evidence has one more measure, the free space of the two scans under
the answer (`training/free_space.py`; SCAN_FEATURES).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from training import datasets, metrics, scanpairs
from training.consensus import consensus, evidence
from training.evaluate import LOW_INLIER_RATIO, network_outputs, replaced_logits
from training.features import N_CORR
from training.free_space import MEASURE, Scene
from training.graph import OnnxNetwork
from training.model import centre, inlier_weights, weighted_rotation

FEATURES = (
    "log_inliers",
    "inlier_ratio",
    "rival_support",
    "overlap",
    "log_flatness",
    "log_spread",
    "log_observability",
    "log_network_degrees",
    "logit_gap",
    "searched",
    "rmse_share",
)
# The scans route's verifier reads one more: how much of one scan the answer puts in space the
# other's sensor saw through (`free_space`), which two scans show and correspondences cannot.
SCAN_FEATURES = (*FEATURES, "log_free_space")
# Right: within the paper's recall tolerance, or the first a card's regime states (`right`);
# grossly wrong: beyond twice it.
TOLERANCE = {"rotation_deg": metrics.RECALL_RE_DEG, "translation_m": metrics.RECALL_TE_M}


def tolerances_of(card: dict) -> list[dict]:
    """The tolerances of a right answer the card's regime states, in its order ([TOLERANCE]
    without one)."""
    return [dict(r) for r in card.get("regime", {}).get("right") or [TOLERANCE]]


def tolerance_of(card: dict) -> dict:
    """The tolerance its verifier judges a card's answers by: its regime's first."""
    return tolerances_of(card)[0]


# Outside these the verifier is never asked (`verdict::Verifier::judge`): inliers spread over
# less than one threshold (every motion fits a scene that small), or flatter than this.
MIN_SPREAD_THRESHOLDS = 1.0
MIN_FLATNESS = 0.005
# ...or with a rival motion (consensus.Rival) at least this well supported: two distinct motions
# explain the data about equally.
MAX_RIVAL_SUPPORT = 0.95
RIDGE = 1e-2
# The card's section each route reads: `/register`'s answers over the network's sampled
# correspondences, and `/register/clouds`'s over every match of two scans, whose evidence
# differs (four times the correspondences, the matching's own outliers).
SECTION = {False: "verifier", True: "scans_verifier"}
BINS = 10


def features(e: dict) -> np.ndarray:
    """The verifier's inputs from one answer's evidence, in SCAN_FEATURES order (FEATURES where
    the evidence has no free space: an answer over correspondences alone)."""
    rival = 0.0 if e["rival"] is None else min(e["rival"]["support"], 2.0)
    scans = [np.log(e["free_space"] + 0.01)] if "free_space" in e else []
    return np.array(
        [
            np.log1p(e["inliers"]),
            e["inliers"] / max(e["correspondences"], 1),
            rival,
            e["overlap"],
            np.log(e["flatness"] + 0.01),
            np.log(e["spread"] / e["threshold"] + 0.01),
            np.log(e["observability"] + 0.01),
            np.log1p(e["network_degrees"]),
            float(np.clip(e["logit_gap"], -20.0, 20.0)),
            float(e["searched"]),
            e["rmse_share"],
            *scans,
        ]
    )


def gate(e: dict) -> str | None:
    """The gate that stops an answer before the regression (`verdict::Verifier::judge`), if any."""
    if e["spread"] < MIN_SPREAD_THRESHOLDS * e["threshold"]:
        return "scene_smaller_than_threshold"
    if e["flatness"] < MIN_FLATNESS:
        return "planar_inliers"
    if e["rival"] is not None and e["rival"]["support"] >= MAX_RIVAL_SUPPORT:
        return "ambiguous"
    return None


def gated(e: dict | None) -> bool:
    """Whether the answer is not judged by the regression: there is none, or a gate stops it."""
    return e is None or gate(e) is not None


def answers(set_name: str, onnx: Path, card: dict, logits_from: str) -> dict:
    """Every pair of `set_name` answered as the service does, ranking by `logits_from`: evidence,
    rotation and translation errors against the truth. Cached."""
    cache = datasets.cache_dir() / "verifier" / f"{set_name}-{onnx.stem}-{logits_from}.json"
    if cache.exists():
        return json.loads(cache.read_text())
    data = datasets.load_sets([set_name])
    net = OnnxNetwork(onnx, threads=1)
    outputs = network_outputs(net, data["correspondences"], card["input_centering"])
    rows = []
    for i, (pair, out) in enumerate(zip(data["correspondences"], outputs, strict=True)):
        logits = replaced_logits(logits_from, i, out["logits"], data["labels"][i])
        network = (out["rotation"].astype(np.float64), out["translation"].astype(np.float64))
        truth = (data["rotation"][i].astype(np.float64), data["translation"][i].astype(np.float64))
        row = answered(pair, logits, card["inlier_threshold_m"], network, truth)
        rows.append({**row, "kind": int(data["kind"][i]), "inlier_ratio": float(data["labels"][i].mean())})
    return cached(cache, {"set": set_name, "model": onnx.stem, "logits": logits_from, "rows": rows})


def scan_answers(set_name: str, onnx: Path, card: dict, logits_from: str) -> dict:
    """Every raw scan pair of `set_name` (`training.scanpairs generate`) answered as
    `/register/clouds` answers it: the binary's correspondences (`scanpairs.correspondences`),
    the network over them in chunks of its N (`scan_network`), the consensus twin over all of
    them and its evidence; with the network's logits, right or wrong is that of the binary's own
    answer (`scanpairs.served`), the same consensus answer refined on the scans. Cached, the
    correspondences too."""
    cache = datasets.cache_dir() / "verifier" / f"scans-{set_name}-{onnx.stem}-{logits_from}.json"
    voxel, threshold = card["voxel_size_m"], card["inlier_threshold_m"]
    kept = datasets.cache_dir() / "verifier" / f"scans-{set_name}-{voxel}"
    paths = sorted(datasets.set_dir(set_name).glob("pair-*.npz"))
    if cache.exists():
        found = json.loads(cache.read_text())
        if found.get("free_space_measure") == MEASURE:
            return found
        # Answers cached under another measure of the free space are measured again under the
        # motion each kept; answers that kept none, answered again.
        if all("rotation" in r for r in found["rows"] if r["evidence"] is not None):
            for path, row in zip(paths, found["rows"], strict=True):
                if row["evidence"] is not None:
                    motion = np.array(row["rotation"]), np.array(row["translation"])
                    scene = voxel_scene(voxel_grids(kept, path), voxel)
                    row["evidence"]["free_space"] = scene.contradicted(*motion, threshold)
            return cached(cache, {**found, "free_space_measure": MEASURE})
    net = OnnxNetwork(onnx, threads=2)
    kept.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, path in enumerate(paths):
        z = np.load(path)
        saved, grids = kept / f"{path.stem}.npy", voxel_grids(kept, path)
        if not saved.exists():
            np.save(saved, scanpairs.correspondences(z["source"], z["target"], voxel))
        if not grids.exists():
            np.savez(grids, **{k: scanpairs.voxels(z[k], voxel) for k in ("source", "target")})
        pair = np.load(saved).astype(np.float32)
        scene = voxel_scene(grids, voxel)
        motion = z["transform"].astype(np.float64)
        r_true, t_true = motion[:3, :3], motion[:3, 3]
        labels = (np.linalg.norm(pair[:, :3] @ r_true.T + t_true - pair[:, 3:], axis=1) < threshold).astype(
            np.float32
        )
        logits, network = scan_network(net, pair, card["input_centering"])
        logits = replaced_logits(logits_from, i, logits, labels)
        row = answered(pair, logits, threshold, network, (r_true, t_true), scene)
        if logits_from == "net" and row["evidence"] is not None:
            # What the route answers is this answer refined on the scans: right or wrong is
            # that one's (the refinement has no twin, so other logits keep the consensus's).
            refined = np.array(scanpairs.served(z["source"], z["target"], voxel, onnx)["transform"])
            row["re_consensus"], row["te_consensus"] = row["re"], row["te"]
            row["re"], row["te"] = scanpairs.errors(motion, refined)
        rows.append({**row, "kind": int(z["kind"]), "inlier_ratio": float(labels.mean())})
    return cached(
        cache,
        {
            "set": set_name,
            "model": onnx.stem,
            "logits": logits_from,
            "route": "scans",
            "free_space_measure": MEASURE,
            "rows": rows,
        },
    )


def voxel_grids(kept: Path, pair: Path) -> Path:
    """Where `scan_answers` keeps a scan pair's two voxel grids, the free space's input."""
    return kept / f"{pair.stem}-voxels.npz"


def voxel_scene(grids: Path, voxel: float) -> Scene:
    """The free space's scene of two kept voxel grids (`voxel_grids`)."""
    g = np.load(grids)
    return Scene(g["source"], g["target"], voxel)


def scan_network(net: OnnxNetwork, pair: np.ndarray, centering: str) -> tuple[np.ndarray, tuple]:
    """The network on a scan pair's K correspondences as `core::clouds::score` runs it: chunks
    of its N as one batch (the last filled up with its own rows again), each centred on its
    own; the logits of every row, and the network's estimate as `solver::network_estimate`
    makes it, every row weighted, about the first chunk's centres and translation (that chunk
    is the sampled input)."""
    k, n = len(pair), N_CORR
    chunks = [c + np.arange(n) % min(n, k - c) for c in range(0, k, n)]
    with torch.no_grad():
        centred, cx, cy = centre(torch.from_numpy(np.stack([pair[c] for c in chunks])), centering)
        t_net, out = net(centred)
        logits = torch.cat([out[b, : min(n, k - c)] for b, c in enumerate(range(0, k, n))])
        x = torch.from_numpy(pair[:, :3]) - cx[0]
        y = torch.from_numpy(pair[:, 3:]) - cy[0] - t_net[0]
        r = weighted_rotation(x[None], y[None], inlier_weights(logits)[None])[0]
        t = t_net[0] + cy[0] - r @ cx[0]
    return logits.numpy(), (r.numpy().astype(np.float64), t.numpy().astype(np.float64))


def answered(
    pair: np.ndarray,
    logits: np.ndarray,
    threshold: float,
    network: tuple,
    truth: tuple,
    scene: Scene | None = None,
) -> dict:
    """The consensus's answer to one pair: its evidence (with the free space of two scans'
    `scene`, as `/register/clouds` adds it) and its errors against the true motion (`truth`, R
    and t); no evidence, and the largest errors, where it found none."""
    found = consensus(pair, logits, threshold, network=network)
    if found is None:
        return {"evidence": None, "re": 180.0, "te": 1e9}
    e = evidence(pair, logits, threshold, found, network)
    row = {
        "evidence": e,
        "re": float(metrics.rotation_error_deg(truth[0], found.rotation)),
        "te": float(metrics.translation_error(truth[1], found.translation)),
    }
    if scene is not None:
        e["free_space"] = scene.contradicted(found.rotation, found.translation, threshold)
        # The motion is kept, so that a new measure of the free space needs no answer again.
        row["rotation"], row["translation"] = found.rotation.tolist(), found.translation.tolist()
    return row


def cached(path: Path, result: dict) -> dict:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result))
    return result


def outcome(rows: list[dict], tolerance: dict = TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """Per answer: right (within `tolerance`), grossly wrong (beyond twice it)."""
    re, te = np.array([r["re"] for r in rows]), np.array([r["te"] for r in rows])
    right = (re < tolerance["rotation_deg"]) & (te < tolerance["translation_m"])
    gross = (re > 2 * tolerance["rotation_deg"]) | (te > 2 * tolerance["translation_m"])
    return right, gross


def fit_logistic(x: np.ndarray, y: np.ndarray, ridge: float = RIDGE) -> tuple[np.ndarray, float]:
    """L2-regularised logistic regression by Newton's method (the bias unpenalised)."""
    a = np.hstack([x, np.ones((len(x), 1))])
    w = np.zeros(a.shape[1])
    penalty = np.full(a.shape[1], ridge * len(x))
    penalty[-1] = 0.0
    for _ in range(100):
        p = 1 / (1 + np.exp(-a @ w))
        grad = a.T @ (p - y) + penalty * w
        hess = (a * (p * (1 - p))[:, None]).T @ a + np.diag(penalty) + 1e-9 * np.eye(len(w))
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return w[:-1], float(w[-1])


class Verifier:
    """The card's `verifier` section, and the confidence it gives an answer."""

    def __init__(self, section: dict):
        self.section = section
        self.columns = [SCAN_FEATURES.index(name) for name in section["features"]]
        self.mean, self.scale = np.array(section["mean"]), np.array(section["scale"])
        self.weights, self.bias = np.array(section["weights"]), section["bias"]

    @classmethod
    def fit(cls, rows: list[dict], tolerance: dict = TOLERANCE, names: tuple = FEATURES) -> Verifier:
        """Fitted on `rows` over the features `names` (all of a route's, FEATURES or
        SCAN_FEATURES, but for an ablation: the service reads a card's section only with every
        feature its route computes)."""
        columns = [SCAN_FEATURES.index(name) for name in names]
        kept = [r for r in rows if not gated(r["evidence"])]
        x = np.stack([features(r["evidence"])[columns] for r in kept])
        right, _ = outcome(kept, tolerance)
        mean, scale = x.mean(0), x.std(0)
        scale[scale < 1e-9] = 1.0
        z = (x - mean) / scale
        weights, bias = fit_logistic(z, right.astype(float))
        # A gate's answers get the share of them that were right.
        stopped = {name: [] for name in ("scene_smaller_than_threshold", "planar_inliers", "ambiguous")}
        for r, ok in zip(rows, outcome(rows, tolerance)[0], strict=True):
            if r["evidence"] is not None and gate(r["evidence"]) is not None:
                stopped[gate(r["evidence"])].append(ok)
        return cls(
            {
                "features": list(names),
                "mean": mean.tolist(),
                "scale": scale.tolist(),
                "weights": weights.tolist(),
                "bias": bias,
                "right_mean": z[right].mean(0).tolist(),
                "min_confidence": 0.5,
                "min_spread_thresholds": MIN_SPREAD_THRESHOLDS,
                "min_flatness": MIN_FLATNESS,
                "max_rival_support": MAX_RIVAL_SUPPORT,
                "gate_confidence": {k: float(np.mean(v)) if v else 0.0 for k, v in stopped.items()},
                "tolerance": dict(tolerance),
            }
        )

    @classmethod
    def fitted(cls, rows: list[dict], tolerance: dict, names: tuple, target: float) -> Verifier:
        """`fit` on `rows`, its `min_confidence` the operating point on them at `target`."""
        verifier = cls.fit(rows, tolerance, names)
        verifier.section["min_confidence"] = operating_point(
            verifier.confidence(rows), judged(rows), outcome(rows, tolerance)[1], target
        )
        return verifier

    def confidence(self, rows: list[dict]) -> np.ndarray:
        """Per answer, as the service gives it: 0 without one, a gate's share, else the regression."""
        out = np.zeros(len(rows))
        for i, r in enumerate(rows):
            e = r["evidence"]
            if e is None:
                continue
            if gate(e) is not None:
                out[i] = self.section["gate_confidence"][gate(e)]
                continue
            z = (features(e)[self.columns] - self.mean) / self.scale
            out[i] = 1 / (1 + np.exp(-(self.bias + z @ self.weights)))
        return out


def judged(rows: list[dict]) -> np.ndarray:
    """Per answer: whether the regression judges it (there is one, and no gate stopped it); only
    those can be valid."""
    return np.array([not gated(r["evidence"]) for r in rows], dtype=bool)


def operating_point(confidence: np.ndarray, judged: np.ndarray, gross: np.ndarray, target: float) -> float:
    """The lowest confidence at which at most `target` of the valid answers (judged, and at or
    above it) are grossly wrong, with at least one valid."""
    for c in np.round(np.arange(0.0, 1.0, 0.01), 2):
        valid = judged & (confidence >= c)
        if valid.any() and gross[valid].mean() <= target:
            return float(c)
    return 1.0


def calibration(confidence: np.ndarray, right: np.ndarray, bins: int = BINS) -> dict:
    """Expected calibration error over equal-width bins, and the diagram's points."""
    edges = np.linspace(0, 1, bins + 1)
    which = np.clip(np.digitize(confidence, edges[1:-1]), 0, bins - 1)
    points, ece = [], 0.0
    for b in range(bins):
        inside = which == b
        if inside.any():
            mean_c, share = float(confidence[inside].mean()), float(right[inside].mean())
            ece += inside.mean() * abs(mean_c - share)
            points.append({"confidence": mean_c, "right": share, "answers": int(inside.sum())})
    return {"ece": float(ece), "bins": points}


def calibrated_ece(confidence: np.ndarray, draws: int = 1000, seed: int = 0) -> dict:
    """The ECE a perfectly calibrated verifier would show on these answers by chance alone: each
    answer drawn right with the probability its confidence states, `draws` times. On a few dozen
    answers that is several hundredths; an ECE above the 95th percentile is miscalibration, below
    it sampling cannot tell."""
    rng = np.random.default_rng(seed)
    eces = [calibration(confidence, rng.random(len(confidence)) < confidence)["ece"] for _ in range(draws)]
    return {"median": float(np.median(eces)), "p95": float(np.quantile(eces, 0.95))}


def report(verifier: Verifier, rows: list[dict], min_confidence: float) -> dict:
    right, gross = outcome(rows, verifier.section["tolerance"])
    confidence = verifier.confidence(rows)
    valid = judged(rows) & (confidence >= min_confidence)
    n_valid = int(valid.sum())
    return {
        "answers": len(rows),
        "right": int(right.sum()),
        "valid": n_valid,
        "valid_right_share": float(right[valid].mean()) if n_valid else None,
        "valid_gross_share": float(gross[valid].mean()) if n_valid else None,
        "valid_recall": float(valid[right].mean()) if right.any() else None,
        **calibration(confidence, right),
        "ece_if_calibrated": calibrated_ece(confidence),
    }


def leave_one_set_out(
    sets: dict[str, list[dict]], tolerance: dict, names: tuple, target: float
) -> dict | None:
    """How the operating point rule holds on a set it did not see: each validation set judged by
    the verifier fitted, and its point chosen, on the others alone; the valid answers and the
    grossly wrong among them pooled over the sets so judged, and the valid recall. A pooled
    share above the bound says the target is too loose for the shift between sets. `None` for
    fewer than two sets."""
    if len(sets) < 2:
        return None
    valid = gross_valid = right_valid = right_all = 0
    for held, rows in sets.items():
        rest = [r for name, others in sets.items() if name != held for r in others]
        verifier = Verifier.fitted(rest, tolerance, names, target)
        right, gross = outcome(rows, tolerance)
        chosen = judged(rows) & (verifier.confidence(rows) >= verifier.section["min_confidence"])
        valid += int(chosen.sum())
        gross_valid += int(gross[chosen].sum())
        right_valid += int((chosen & right).sum())
        right_all += int(right.sum())
    return {
        "valid": valid,
        "grossly_wrong": gross_valid,
        "valid_gross_share": gross_valid / valid if valid else None,
        "valid_recall": right_valid / right_all if right_all else None,
    }


def reliability_diagram(name: str, reports: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.2, 4.2))
    ax.plot([0, 1], [0, 1], color="0.7", lw=1)
    for label, r in reports.items():
        c = [b["confidence"] for b in r["bins"]]
        s = [b["right"] for b in r["bins"]]
        size = [8 + 60 * b["answers"] / r["answers"] for b in r["bins"]]
        ax.plot(c, s, "-", lw=1)
        ax.scatter(c, s, s=size, label=f"{label} logits (ECE {r['ece']:.3f})")
    ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="confidence", ylabel="share right", title=name)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def low_inlier_rows(rows_by_set: dict[str, list[dict]]) -> list[dict]:
    """The held-out pairs under `evaluate.LOW_INLIER_RATIO` true inliers, pooled."""
    return [r for rows in rows_by_set.values() for r in rows if r.get("inlier_ratio", 0.0) < LOW_INLIER_RATIO]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--onnx", type=Path, required=True)
    ap.add_argument("--val", required=True, help="comma-separated validation sets (fit, operating point)")
    ap.add_argument("--test", default="", help="comma-separated held-out sets (report); none: fit only")
    ap.add_argument("--card", type=Path, help="write the verifier into this model card")
    ap.add_argument(
        "--also-card",
        type=Path,
        action="append",
        default=[],
        help="write it into this card too: a variant held to this model's answers (its int8 copy)",
    )
    ap.add_argument(
        "--gross-target", type=float, default=0.005, help="grossly wrong share of valid, validation"
    )
    ap.add_argument("--out", type=Path, default=Path("training/results/verifier"))
    ap.add_argument(
        "--scans",
        action="store_true",
        help="the sets are raw scan pairs (training.scanpairs); fit the card's scans_verifier",
    )
    ap.add_argument(
        "--without",
        choices=SCAN_FEATURES,
        help="an ablation: fit and report without this feature (no --card)",
    )
    args = ap.parse_args()
    if args.without and (args.card or args.also_card):
        ap.error("--without is an ablation: the service reads a verifier only with every feature")
    card = json.loads((args.card or args.onnx.with_suffix(".json")).read_text())

    answered_as = scan_answers if args.scans else answers
    val_sets = {s: answered_as(s, args.onnx, card, "net")["rows"] for s in args.val.split(",")}
    val = [r for rows in val_sets.values() for r in rows]
    tolerance = tolerance_of(card)
    names = tuple(f for f in (SCAN_FEATURES if args.scans else FEATURES) if f != args.without)
    verifier = Verifier.fitted(val, tolerance, names, args.gross_target)
    verifier.section["trained_on"] = {
        "val_sets": args.val.split(","),
        "answers": len(val),
        "gross_target": args.gross_target,
        "command": f"python -m training.verifier{' --scans' if args.scans else ''} (training/README.md#verifier)",
    }
    min_confidence = verifier.section["min_confidence"]
    results = {
        "verifier": verifier.section,
        "validation": report(verifier, val, min_confidence),
        "leave_one_set_out": leave_one_set_out(val_sets, tolerance, names, args.gross_target),
        "sets": {},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    # The consensus ranking by the network's logits, by noise and by the true labels (its
    # ceiling), each judged by the same verifier: what the logits add to the verdict.
    by_logits: dict[str, dict[str, list[dict]]] = {"net": {}, "noise": {}, "labels": {}}
    for name in filter(None, args.test.split(",")):
        per = {}
        for source, sets in by_logits.items():
            rows = answered_as(name, args.onnx, card, source)["rows"]
            sets[name] = rows
            per[source] = report(verifier, rows, min_confidence)
        results["sets"][name] = per
        reliability_diagram(name, per, args.out / f"reliability-{name}.png")
    low = {s: low_inlier_rows(by_logits[s]) for s in by_logits}
    if low["net"]:
        results["sets"]["low-inlier"] = {s: report(verifier, r, min_confidence) for s, r in low.items()}
        reliability_diagram(
            "low-inlier (held-out, under 5%)",
            results["sets"]["low-inlier"],
            args.out / "reliability-low-inlier.png",
        )
    if len(by_logits["net"]) > 1:
        every = {s: [r for rows in sets.values() for r in rows] for s, sets in by_logits.items()}
        results["sets"]["pooled"] = {s: report(verifier, r, min_confidence) for s, r in every.items()}
    (args.out / f"{args.onnx.stem}.json").write_text(json.dumps(results, indent=1))
    for name, per in results["sets"].items():
        for source, r in per.items():
            print(
                f"{name:22s} {source:5s} answers {r['answers']:4d} right {r['right']:4d} valid {r['valid']:4d}"
                f" right/valid {r['valid_right_share'] or 0:.3f} gross/valid {r['valid_gross_share'] or 0:.3f}"
                f" recall {r['valid_recall'] or 0:.3f} ECE {r['ece']:.3f}"
                f" (calibrated by chance: {r['ece_if_calibrated']['median']:.3f}, p95"
                f" {r['ece_if_calibrated']['p95']:.3f})"
            )
    print("min_confidence", min_confidence, "validation", results["validation"])
    print("each validation set judged by a verifier fitted on the others:", results["leave_one_set_out"])
    for path in filter(None, [args.card, *args.also_card]):
        written = json.loads(path.read_text())
        written[SECTION[args.scans]] = verifier.section
        path.write_text(json.dumps(written, indent=2) + "\n")
        print("wrote the verifier into", path)


if __name__ == "__main__":
    main()
