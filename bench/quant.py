"""The int8 variants against fp32: the shipped static one (model/detarnet-indoor-int8.onnx, made by
training/quantize.py) and, for reference, onnxruntime's quantize_dynamic of the MatMuls.

    PYTHONPATH=. ~/.cache/detarnet/venv/bin/python bench/quant.py --pairs 100

Writes the dynamic model to /tmp (never into model/). Speed: the three sessions in one process,
spinning off (so that idle sessions do not steal the cores), alternating one run each on the
same N=2560 pair, medians. Accuracy: the paper's metrics over the val4 pairs through
training.evaluate.run_network with an OnnxNetwork on each model, plus how far the int8 answers
move from the fp32 ones."""

from __future__ import annotations

import argparse
import collections
import datetime
import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np
import onnx
from onnxruntime.quantization import QuantType, quantize_dynamic

from training import metrics
from training.datasets import load_sets
from training.evaluate import run_network
from training.graph import OnnxNetwork
from training.quantize import centred

ROOT = Path(__file__).resolve().parent.parent


def interleaved_ms(nets: dict[str, OnnxNetwork], x: np.ndarray, rounds: int, budget_s: float) -> dict:
    import torch

    times = collections.defaultdict(list)
    xt = torch.from_numpy(x)
    for net in nets.values():
        net(xt)  # warm-up
    start = time.perf_counter()
    for _ in range(rounds):
        for name, net in nets.items():
            t0 = time.perf_counter()
            net(xt)
            times[name].append(1e3 * (time.perf_counter() - t0))
        if time.perf_counter() - start > budget_s:
            break
    return {k: {"median_ms": float(np.median(v)), "runs": len(v)} for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--onnx", type=Path, default=ROOT / "model" / "detarnet-indoor.onnx")
    ap.add_argument(
        "--int8", type=Path, default=ROOT / "model" / "detarnet-indoor-int8.onnx", help="the shipped variant"
    )
    ap.add_argument(
        "--stem", type=Path, default=Path("/tmp/detarnet-indoor.onnx"), help="stem for the /tmp copies"
    )
    ap.add_argument("--set", default="val4")
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=100)
    ap.add_argument("--budget-s", type=float, default=60.0, help="most seconds of the speed loop")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "quant.json")
    args = ap.parse_args()

    # The exporter's value_info trips the quantiser's own shape inference; it is only a hint.
    clean = onnx.load(str(args.onnx))
    del clean.graph.value_info[:]
    stripped = args.stem.with_suffix(".fp32-stripped.onnx")
    onnx.save(clean, str(stripped))
    # For reference, onnxruntime's own dynamic quantiser: by default it only quantises a MatMul
    # whose B (second input) is a constant, and this graph computes W @ x with the weight first,
    # so it catches only the 2 translation-MLP MatMuls. The shipped variant is training/quantize.py's.
    paths = {
        "fp32": args.onnx,
        "int8-static": args.int8,
        "int8-dynamic": args.stem.with_suffix(".int8-dynamic.onnx"),
    }
    quantize_dynamic(
        stripped, paths["int8-dynamic"], op_types_to_quantize=["MatMul"], weight_type=QuantType.QInt8
    )
    ops = {
        name: dict(collections.Counter(node.op_type for node in onnx.load(str(path)).graph.node))
        for name, path in paths.items()
        if name != "fp32"
    }
    card = json.loads(args.onnx.with_suffix(".json").read_text())
    data = load_sets([args.set], limit=args.pairs)
    corr = data["correspondences"]
    nets = {name: OnnxNetwork(path, args.threads, spinning=False) for name, path in paths.items()}

    speed = interleaved_ms(nets, centred(corr[0], card["input_centering"]), args.rounds, args.budget_s)

    accuracy, outputs = {}, {}
    for name, net in nets.items():
        r, t, seconds = run_network(
            net, corr, card["input_centering"], "consensus", card["inlier_threshold_m"]
        )
        re = metrics.rotation_error_deg(data["rotation"], r)
        te = metrics.translation_error(data["translation"], t)
        accuracy[name] = {**metrics.summarize(re, te), "ms_per_pair_median": 1e3 * seconds}
        outputs[name] = (r, t)
    drift = {
        name: {
            "max_rotation_diff_deg": float(metrics.rotation_error_deg(outputs["fp32"][0], r).max()),
            "max_translation_diff_m": float(np.abs(outputs["fp32"][1] - t).max()),
        }
        for name, (r, t) in outputs.items()
        if name != "fp32"
    }
    out = {
        "meta": {
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "onnx_sha256": hashlib.sha256(args.onnx.read_bytes()).hexdigest(),
            "model_training": card.get("training"),
            "int8_ops": ops,
            "n": int(corr.shape[1]),
            "threads": args.threads,
            "loadavg": os.getloadavg(),
            "training_done": Path("/tmp/training-done").exists(),
        },
        "speed": speed,
        "speedup_vs_fp32": {k: speed["fp32"]["median_ms"] / v["median_ms"] for k, v in speed.items()},
        "accuracy": accuracy,
        "vs_fp32": drift,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps({k: out[k] for k in ("speed", "speedup_vs_fp32", "vs_fp32")}, indent=1))
    for name, a in accuracy.items():
        print(
            f"{name}: recall {a['recall']:.3f} MRE {a['mre_deg']:.2f} MTE {a['mte_m']:.3f} pairs {a['pairs']}"
        )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
