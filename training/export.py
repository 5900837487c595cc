"""Export a DetarNet checkpoint to the ONNX contract of docs/design.md#contracts, with its card and golden file.

The card is the single place where serving learns how the model expects its input (centring,
thresholds) and how well it did on validation; the golden file pins the whole serving stack
(network, weighted SVD, un-centring) to PyTorch's answer. This module is the command line and the
card; the graph itself is `graph.py`'s, the golden files `golden.py`'s.

    python -m training.export --checkpoint ~/.cache/detarnet/runs/indoor/best.pt --metrics eval.json
    python -m training.export --refresh-consensus     # the estimator (or its evidence) changed, the models did not
    python -m training.export --twin-pairs model/detarnet-indoor-small.onnx
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from pathlib import Path

import torch

from training.fixtures import write_nan_network
from training.golden import (
    INLIER_THRESHOLD_M,
    MODEL_GOLDEN_DIR,
    TWIN_GOLDEN,
    TWIN_SETS,
    refresh_consensus_answers,
    twin_pairs,
    write_consensus_golden,
    write_free_space_golden,
    write_golden,
)
from training.graph import OPSET, export_onnx
from training.model import DEFAULT_CENTERING, DetarNet, ModelConfig


def load_checkpoint(path: Path) -> tuple[DetarNet, dict]:
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    net = DetarNet(ModelConfig(**ckpt["model_config"]))
    net.load_state_dict(ckpt["model"])
    return net, ckpt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path)
    src.add_argument("--random-init", type=int, metavar="SEED", help="fixed random weights (for tests)")
    src.add_argument(
        "--twin-pairs",
        type=Path,
        metavar="ONNX",
        help=f"only write {TWIN_GOLDEN} from the held-out sets {sorted(TWIN_SETS)} and this model",
    )
    src.add_argument(
        "--refresh-consensus",
        action="store_true",
        help="only re-derive the golden files' consensus answers from their logits and the free-space twin's (estimator or evidence changes)",
    )
    ap.add_argument("--name", default="detarnet-indoor")
    ap.add_argument("--version", default="0.1.0")
    ap.add_argument("--model-dir", type=Path, default=Path("model"))
    ap.add_argument("--metrics", type=Path, help="validation metrics JSON (from evaluate.py) for the card")
    ap.add_argument(
        "--inlier-threshold", type=float, help="metres (default: the checkpoint's train_config, else 0.1)"
    )
    ap.add_argument("--voxel-size", type=float, default=0.05, help="metres: the scans' voxel of the regime")
    ap.add_argument("--regime", default="", help="the data the model is for, in words (into the card)")
    ap.add_argument(
        "--right",
        action="append",
        default=[],
        metavar="DEG,M",
        help="a tolerance of a right answer in this regime (repeatable; into the card's regime)",
    )
    args = ap.parse_args()

    if args.twin_pairs:
        TWIN_GOLDEN.write_text(json.dumps(twin_pairs(args.twin_pairs)))
        print("wrote", TWIN_GOLDEN)
        return
    if args.refresh_consensus:
        # The NaN network's fixture holds a golden answer too: it is rewritten whole.
        rewritten = [
            *refresh_consensus_answers(args.model_dir),
            *write_nan_network(),
            write_free_space_golden(),
        ]
        print("rewrote", ", ".join(map(str, rewritten)))
        return
    if args.checkpoint:
        net, ckpt = load_checkpoint(args.checkpoint)
        training = {k: ckpt[k] for k in ("train_config", "step", "data") if k in ckpt}
        centering = ckpt["train_config"]["input_centering"]
        threshold = ckpt["train_config"].get("inlier_threshold", INLIER_THRESHOLD_M)
    else:
        torch.manual_seed(args.random_init)
        net, training = DetarNet(), {"note": f"untrained, random weights from seed {args.random_init}"}
        centering = DEFAULT_CENTERING
        threshold = INLIER_THRESHOLD_M
    if args.inlier_threshold is not None:
        threshold = args.inlier_threshold
    net.eval()
    golden_name = f"{MODEL_GOLDEN_DIR}/{args.name}.json"
    golden_path = args.model_dir / golden_name
    golden_path.parent.mkdir(parents=True, exist_ok=True)
    onnx_path = args.model_dir / f"{args.name}.onnx"
    export_onnx(net, onnx_path)
    write_golden(net, args.name, centering, golden_path, threshold=threshold)
    write_consensus_golden()
    write_free_space_golden()

    card = {
        "name": args.name,
        "version": args.version,
        "exported": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "onnx": onnx_path.name,
        "onnx_sha256": hashlib.sha256(onnx_path.read_bytes()).hexdigest(),
        "opset": OPSET,
        "inputs": {"correspondences": "float32 [B, N, 6], x then y, metres"},
        "outputs": {"translation": "float32 [B, 3]", "logits": "float32 [B, N]"},
        "input_centering": centering,
        "inlier_threshold_m": threshold,
        "voxel_size_m": args.voxel_size,
        "correspondences_per_pair": 2560,
        "parameters": sum(p.numel() for p in net.parameters()),
        "model_config": net.cfg.to_dict(),
        "training": training,
        "validation": json.loads(args.metrics.read_text()) if args.metrics else None,
        "golden": golden_name,
    }
    if args.regime or args.right:
        right = [
            dict(zip(("rotation_deg", "translation_m"), map(float, r.split(",")), strict=True))
            for r in args.right
        ]
        card["regime"] = {"data": args.regime, "voxel_size_m": args.voxel_size, "right": right}
    (args.model_dir / f"{args.name}.json").write_text(json.dumps(card, indent=2) + "\n")
    print(f"wrote {onnx_path}, {args.model_dir / (args.name + '.json')}, {golden_path}")


if __name__ == "__main__":
    main()
