"""What the second, wider search buys and costs: every pair of generated sets with known motion
through the release server's `/register`, answered twice, with the second pass off, and with it
forced (`min_confidence` 1, so that no first answer is valid and the wide search always runs, its
answer taken where the verifier rates it higher). From the two, the service's answer at any
operating point follows: the first where it is valid there, else the wide one where it was taken.

    python bench/second_pass.py --sets hard-fragments,hard-gap25,hard-gap50,hard-gap100,paper-test \\
        --val verify-val-fragments,verify-val-gaps,verify-val-adjacent --out bench/results/second_pass.json

`--scans`: the sets are raw scan pairs (`training.scanpairs generate`) sent to
`/register/clouds` (multipart NPY, the Python client), judged by the card's `scans_verifier`,
whose second-pass point `--card` then writes; right and wrong are those of the answers the
service gives, refined on the scans. `--model` asks for another model than the default; right
and grossly wrong are by the asked card's tolerance (`training.verifier.tolerance_of`).

Per set, at the model card's operating point, first pass alone and both: right answers,
valid ones, valid and right, valid and grossly wrong, valid recall (valid and right over right),
ECE; how many answers the second pass gave; and the wide search's time (solve time with it forced
minus without, per pair). The validation sets show that the card's operating point, chosen on
first answers, still holds its gross-error target with both passes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import urllib.request
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "clients" / "python"))
from detarnet_client import Client

from bench.server import ROOT, Server
from training import datasets, metrics
from training.evaluate import LOW_INLIER_RATIO
from training.verifier import calibration, outcome, tolerance_of

MODELS = ROOT / "model"
# The answers themselves, per route and model, for --reuse.
ROWS = Path(os.environ.get("DETARNET_CACHE", Path.home() / ".cache" / "detarnet")) / "bench"


def rows_path(section: str, model: str | None) -> Path:
    route = "scans-" if section == "scans_verifier" else ""
    return ROWS / f"second_pass-{route}{f'{model}-' if model else ''}rows.json"


# The reasons that say no motion was judged (the solver's, or a card without a verifier): such an
# answer is valid at no operating point.
UNJUDGED = {
    "too_few_correspondences",
    "zero_weight",
    "degenerate_geometry",
    "rank_deficient",
    "too_few_inliers",
    "non_finite",
    "network_non_finite",
    "unverified",
}
# The gates' reasons, which the regression also gives where that feature weighs most against an
# answer it judged (`verdict::Verifier::judge`): a gate's answer has the card's gate confidence
# for its reason, as the service reports it, bit for bit.
GATES = ("scene_smaller_than_threshold", "planar_inliers", "ambiguous")


def judged(answer: dict, gate_confidence: dict) -> bool:
    """Whether the verifier's regression judged `answer` (no gate stopped it): only such an
    answer is valid at any operating point."""
    reason = answer["reason"]
    if reason in UNJUDGED:
        return False
    return not (reason in GATES and answer["confidence"] == gate_confidence[reason])


def post(port: int, body: dict) -> dict:
    request = urllib.request.Request(
        f"http://127.0.0.1:{port}/register",
        data=json.dumps(body).encode(),
        headers={"content-type": "application/json"},
    )
    with urllib.request.urlopen(request, timeout=120) as r:
        return json.load(r)


def scans_post(port: int, body: dict) -> dict:
    """`post` for a scan pair: `body` holds `source` and `target` arrays and the options."""
    options = {k: v for k, v in body.items() if k not in ("source", "target")}
    answer = Client(f"http://127.0.0.1:{port}", timeout=600).register_clouds(
        body["source"], body["target"], **options
    )
    return {
        "rotation": answer.rotation,
        "translation": answer.translation,
        "confidence": answer.confidence,
        "reason": answer.reason,
        "search_pass": answer.search_pass,
        "timing_ms": answer.timing_ms,
    }


def scored(answer: dict, rotation: np.ndarray, translation: np.ndarray, card: dict) -> dict:
    re = float(metrics.rotation_error_deg(rotation.astype(np.float64), np.array(answer["rotation"])))
    te = float(metrics.translation_error(translation, np.array(answer["translation"])))
    (right,), (gross,) = outcome([{"re": re, "te": te}], card["tolerance"])
    return {
        "confidence": answer["confidence"],
        "judged": judged(answer, card["gate_confidence"]),
        "right": bool(right),
        "gross": bool(gross),
        "pass": answer["search_pass"],
        "solve_ms": answer["timing_ms"]["solve"],
    }


def requests(name: str, limit: int | None, scans: bool):
    """(request body, true rotation, true translation, true inlier ratio) for each pair of
    `name`: its correspondences, or with `scans` its two scans."""
    if scans:
        for path in sorted(datasets.set_dir(name).glob("pair-*.npz"))[:limit]:
            z = np.load(path)
            motion = z["transform"]
            body = {"source": z["source"].astype(np.float32), "target": z["target"].astype(np.float32)}
            yield body, motion[:3, :3], motion[:3, 3], float(z["inlier_ratio"])
        return
    data = datasets.load_sets([name])
    for i, pair in enumerate(data["correspondences"][:limit]):
        body = {"correspondences": pair.astype(np.float64).tolist()}
        yield body, data["rotation"][i], data["translation"][i], float(data["labels"][i].mean())


def answered(
    port: int, name: str, limit: int | None, scans: bool, model: str | None, card: dict
) -> list[dict]:
    """Each pair of `name` asked twice, with the second pass off and forced, scored by `card` (the
    verifier section's gate confidences, and the tolerance of a right answer)."""
    ask = scans_post if scans else post
    named = {"model": model} if model else {}
    rows = []
    for body, rotation, translation, inlier_ratio in requests(name, limit, scans):
        first = ask(port, {**body, **named, "second_pass": False})
        forced = ask(port, {**body, **named, "min_confidence": 1.0})
        rows.append(
            {
                "first": scored(first, rotation, translation, card),
                "forced": scored(forced, rotation, translation, card),
                "inlier_ratio": inlier_ratio,
            }
        )
    return rows


def at(rows: list[dict], min_confidence: float, second_point: float | None) -> tuple[list[dict], np.ndarray]:
    """The service's answers at `min_confidence` (`core::answer`), with the second pass at its
    operating point `second_point` or (None) without it, and which are the second's; each
    answer with the point it is valid at."""
    final, second = [], []
    for r in rows:
        first, forced = r["first"], r["forced"]
        valid = first["judged"] and first["confidence"] >= min_confidence
        take = second_point is not None and not valid and forced["pass"] == "second"
        point = max(second_point, min_confidence) if take else min_confidence
        final.append({**(forced if take else first), "point": point, "inlier_ratio": r["inlier_ratio"]})
        second.append(take)
    return final, np.array(second, dtype=bool)


def second_operating_point(rows: list[dict], min_confidence: float, target: float) -> float:
    """The lowest point, at least `min_confidence`, at which at most `target` of the second
    pass's valid answers on these (validation) pairs are grossly wrong."""
    for c in np.round(np.arange(min_confidence, 1.0, 0.01), 2):
        final, second = at(rows, min_confidence, float(c))
        valid = [a for a, s in zip(final, second, strict=True) if s and a["judged"] and a["confidence"] >= c]
        if not valid or np.mean([a["gross"] for a in valid]) <= target:
            return float(c)
    return 1.0


def summary(final: list[dict], second: np.ndarray) -> dict:
    right = np.array([a["right"] for a in final])
    gross = np.array([a["gross"] for a in final])
    confidence = np.array([a["confidence"] for a in final])
    points = np.array([a["point"] for a in final])
    valid = np.array([a["judged"] for a in final]) & (confidence >= points)
    return {
        "answers": len(final),
        "right": int(right.sum()),
        "valid": int(valid.sum()),
        "valid_right": int((valid & right).sum()),
        "valid_gross": int((valid & gross).sum()),
        "valid_gross_share": float(gross[valid].mean()) if valid.any() else None,
        "valid_recall": float(valid[right].mean()) if right.any() else None,
        "ece": calibration(confidence, right)["ece"],
        "second": int(second.sum()),
    }


def served(
    names: list[str], limit: int | None, section: str, model: str | None
) -> tuple[dict[str, list[dict]], float]:
    """Every pair of `names` answered by the release server (`answered`) with `model` (None: the
    default), and its card's operating point. The server runs on a copy of model/ whose cards
    have a second-pass point (their own operating point where they have none): a card without
    one has no second search."""
    with tempfile.TemporaryDirectory() as root:
        # Cards name their golden pairs relative to the model directory's parent.
        models = Path(root) / "model"
        shutil.copytree(MODELS, models)
        (Path(root) / "tests").symlink_to(ROOT / "tests")
        for card_path in models.glob("*.json"):
            card = json.loads(card_path.read_text())
            if section in card:
                card[section].setdefault("second_pass_min_confidence", card[section]["min_confidence"])
                card_path.write_text(json.dumps(card))
        with Server(model_dir=models) as server:
            with urllib.request.urlopen(f"http://127.0.0.1:{server.http}/info") as r:
                info = json.load(r)
            asked = next(m for m in info["models"] if m["name"] == (model or info["default_model"]))
            verifier = asked["card"][section]
            card = {"gate_confidence": verifier["gate_confidence"], "tolerance": tolerance_of(asked["card"])}
            scans = section == "scans_verifier"
            answers = {n: answered(server.http, n, limit, scans, model, card) for n in names}
            return answers, verifier["min_confidence"]


def report(rows: list[dict], c: float, second_point: float) -> dict:
    wide_ms = [r["forced"]["solve_ms"] - r["first"]["solve_ms"] for r in rows]
    return {
        "first": summary(*at(rows, c, None)),
        "both": summary(*at(rows, c, second_point)),
        "wide_search_ms_median": statistics.median(wide_ms),
        "wide_search_ms_p90": float(np.percentile(wide_ms, 90)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", required=True, help="comma-separated held-out sets")
    ap.add_argument("--val", default="", help="comma-separated validation sets (the second pass's point)")
    ap.add_argument("--limit", type=int, default=None, help="pairs per set (smoke runs)")
    ap.add_argument("--gross-target", type=float, default=0.005, help="grossly wrong share, validation")
    ap.add_argument(
        "--reuse",
        type=Path,
        nargs="*",
        default=[],
        help=f"earlier answers to reuse (as in {rows_path('verifier', None)})",
    )
    ap.add_argument("--scans", action="store_true", help="the sets are raw scan pairs: /register/clouds")
    ap.add_argument("--model", help="the model to ask for (a card in model/); absent: the default")
    ap.add_argument("--card", type=Path, help="write the second pass's point into this model card")
    ap.add_argument(
        "--also-card",
        type=Path,
        action="append",
        default=[],
        help="write it into this card too: a variant that carries this model's verifier (its int8 copy)",
    )
    ap.add_argument("--out", type=Path, default=Path("bench/results/second_pass.json"))
    args = ap.parse_args()
    val, held_out = list(filter(None, args.val.split(","))), list(filter(None, args.sets.split(",")))
    section = "scans_verifier" if args.scans else "verifier"
    rows: dict[str, list[dict]] = {}
    c = None
    for earlier in args.reuse:
        old = json.loads(earlier.read_text())
        c = old["min_confidence"]
        rows.update({k: v for k, v in old["rows"].items() if k in val + held_out})
    missing = [n for n in val + held_out if n not in rows]
    if missing:
        answers, c = served(missing, args.limit, section, args.model)
        rows.update(answers)
    pooled_val = [r for n in val for r in rows[n]]
    second_point = second_operating_point(pooled_val, c, args.gross_target) if pooled_val else c
    results: dict = {
        "min_confidence": c,
        "second_pass_min_confidence": second_point,
        "sets": {},
        "validation": {},
    }
    for group, names in (("validation", val), ("sets", held_out)):
        for name in names:
            results[group][name] = report(rows[name], c, second_point)
    low = [r for n in held_out for r in rows[n] if r["inlier_ratio"] < LOW_INLIER_RATIO]
    if low:
        results["sets"]["low-inlier"] = report(low, c, second_point)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    # The answers themselves, for --reuse: too many to keep beside the results.
    kept = rows_path(section, args.model)
    kept.parent.mkdir(parents=True, exist_ok=True)
    kept.write_text(json.dumps({"min_confidence": c, "rows": rows}))
    print(
        f"min_confidence {c}, second pass valid at {second_point} (chosen on {len(pooled_val)} validation pairs)"
    )
    for group in ("validation", "sets"):
        for name, per in results[group].items():
            for passes in ("first", "both"):
                s = per[passes]
                print(
                    f"{group:10s} {name:22s} {passes:5s} right {s['right']:4d} valid {s['valid']:4d}"
                    f" valid&right {s['valid_right']:4d} valid&gross {s['valid_gross']:3d}"
                    f" recall {s['valid_recall'] or 0:.3f} ECE {s['ece']:.3f} second {s['second']:3d}"
                )
            print(
                f"{'':33s} wide search {per['wide_search_ms_median']:.1f} ms median, p90 {per['wide_search_ms_p90']:.1f}"
            )
    for path in filter(None, [args.card, *args.also_card]):
        card = json.loads(path.read_text())
        card[section]["second_pass_min_confidence"] = second_point
        path.write_text(json.dumps(card, indent=2) + "\n")
        print("wrote second_pass_min_confidence into", path)


if __name__ == "__main__":
    main()
