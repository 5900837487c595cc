"""Static int8 variant of an exported model, for onnxruntime's integer GEMM on this CPU.

    python -m training.quantize --onnx model/detarnet-indoor.onnx --metrics training/results/val4-int8.json

Every 1x1 convolution of the export is `W @ x` with the weights as MatMul's first input. MLAS
runs an integer GEMM fast (VNNI / AMX, ~4x fp32 on the 128x128 layers here) only for uint8 A
times int8 B, so the weights become uint8 and the activations int8. onnxruntime's own quantiser
cannot produce that: dynamic quantisation quantises a MatMul only when its *second* input is
constant and makes activations uint8 (the slow int8 x uint8 path, BENCHMARKS.md, "int8").

The weights are 7-bit: levels -63..63 stored around zero point 64, so every stored byte is at
most 127. x86 CPUs without VNNI multiply uint8 x int8 with `vpmaddubsw`, which adds two
products in a signed 16-bit lane and saturates: with full-range bytes (255 x -128, twice) the
sum overflows and the answer is wrong on those CPUs only. With bytes <= 127 the largest sum is
2 x 127 x 128 = 32512, so every kernel computes the same exact integers on every CPU, whatever
the activations. Each target MatMul becomes

    QuantizeLinear(x, s_x, z_x) -> com.microsoft.MatMulIntegerToFloat(W_u8, x_q, s_w * s_x, 1, 64, z_x)

with one static activation scale per tensor, calibrated (min / max) on training pairs, never
on validation pairs. Calibration is robust here because most quantised inputs follow a context
normalisation and a ReLU; a ReLU in front of the quantiser is then redundant and onnxruntime
drops it. Small products (the 3- and 6-channel embedding, the 1-row heads) and the products of
two activations stay fp32.

The card is the fp32 model's with the new name, the quantisation settings and the variant's own
validation numbers. It names the fp32 model's golden file, not one of its own: the variant must
give its source's answer there (the same inliers, R and t) on every CPU, with logits within
`LOGIT_TOLERANCE`, so no golden taken on one CPU can hide a kernel that differs on another.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper

from training.datasets import load_sets
from training.model import centre

MIN_SIDE = 32  # quantise W @ x only where W is at least this many rows and columns
WEIGHT_ZERO_POINT = 64
WEIGHT_LEVELS = 63  # |level| at most this: stored bytes 1..127, never saturating (above)
# A one-ulp change of the input (float32 vs float64 centring, another CPU's fp32 kernels) flips
# some roundings of the quantisers, and the flips compound over 66 quantised layers, so the
# logits are held to the fp32 source only this loosely; its answer (consensus R, t and inliers)
# is held to the source's own tolerance.
LOGIT_TOLERANCE = 0.75


def targets(model: onnx.ModelProto) -> list[onnx.NodeProto]:
    """MatMuls `W @ x` with a constant 2-D W of at least MIN_SIDE rows and columns."""
    weights = {i.name: i for i in model.graph.initializer}
    found = []
    for node in model.graph.node:
        if node.op_type != "MatMul" or node.input[0] not in weights or node.input[1] in weights:
            continue
        dims = weights[node.input[0]].dims
        if len(dims) == 2 and min(dims) >= MIN_SIDE:
            found.append(node)
    return found


def centred(correspondences: np.ndarray, centering: str) -> np.ndarray:
    """[N, 6] in the caller's frame -> the network's [1, N, 6] input, as numpy."""
    return centre(torch.from_numpy(correspondences)[None], centering)[0].numpy()


def calibrate(model: onnx.ModelProto, pairs: np.ndarray, centering: str) -> dict:
    """Range (min, max) over the pairs of every `targets` MatMul's activation, from the fp32 graph."""
    import onnxruntime as ort

    inputs = sorted({n.input[1] for n in targets(model)})
    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    for name in inputs:
        probe.graph.output.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, None))
    session = ort.InferenceSession(probe.SerializeToString(), providers=["CPUExecutionProvider"])
    lo = dict.fromkeys(inputs, 0.0)  # ranges always include 0, so 0 is exact
    hi = dict.fromkeys(inputs, 0.0)
    for pair in pairs:
        values = session.run(inputs, {"correspondences": centred(pair, centering)})
        for name, value in zip(inputs, values, strict=True):
            lo[name] = min(lo[name], float(value.min()))
            hi[name] = max(hi[name], float(value.max()))
    return {name: (lo[name], hi[name]) for name in inputs}


def activation_quantisation(lo: float, hi: float) -> tuple[float, int]:
    """Asymmetric int8 (scale, zero point) covering [lo, hi], which contains 0."""
    scale = (hi - lo) / 255.0 or 1.0
    return scale, int(np.clip(np.round(-128 - lo / scale), -128, 127))


def weight_quantisation(w: np.ndarray) -> tuple[np.ndarray, float]:
    """Symmetric 7-bit levels of the whole matrix, stored as uint8 around WEIGHT_ZERO_POINT, and
    their scale. One scale per matrix, not per row: a per-row scale makes MatMulIntegerToFloat
    rescale in a separate broadcast pass (~1.5x its time here) and bought no recall."""
    scale = float(np.abs(w).max()) / WEIGHT_LEVELS or 1.0
    levels = np.clip(np.round(w / scale), -WEIGHT_LEVELS, WEIGHT_LEVELS) + WEIGHT_ZERO_POINT
    return levels.astype(np.uint8), scale


def quantise(model: onnx.ModelProto, ranges: dict) -> onnx.ModelProto:
    """The graph with every `targets` MatMul replaced by QuantizeLinear + MatMulIntegerToFloat."""
    graph = model.graph
    weights = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    chosen = {n.output[0] for n in targets(model)}
    nodes, added, quantised, weight_scale = [], [], {}, {}
    for node in graph.node:
        if node.output[0] not in chosen:
            nodes.append(node)
            continue
        w_name, x = node.input
        out = node.output[0]
        scale_x, zero_x = activation_quantisation(*ranges[x])
        if x not in quantised:  # one quantiser per activation, shared by its consumers
            q = f"{x}/int8"
            added += [
                numpy_helper.from_array(np.array(scale_x, np.float32), f"{q}/scale"),
                numpy_helper.from_array(np.array(zero_x, np.int8), f"{q}/zero_point"),
            ]
            nodes.append(helper.make_node("QuantizeLinear", [x, f"{q}/scale", f"{q}/zero_point"], [q]))
            quantised[x] = q
        q = quantised[x]
        if w_name not in weight_scale:  # the Siamese convolutions share weights across clouds
            levels, weight_scale[w_name] = weight_quantisation(weights[w_name])
            added += [
                numpy_helper.from_array(levels, f"{w_name}/uint8"),
                numpy_helper.from_array(np.array(WEIGHT_ZERO_POINT, np.uint8), f"{w_name}/zero_point"),
            ]
        added += [
            numpy_helper.from_array(np.array(weight_scale[w_name] * scale_x, np.float32), f"{out}/scale"),
            numpy_helper.from_array(np.array(1.0, np.float32), f"{out}/unit_scale"),
        ]
        nodes.append(
            helper.make_node(
                "MatMulIntegerToFloat",
                [
                    f"{w_name}/uint8",
                    q,
                    f"{out}/scale",
                    f"{out}/unit_scale",
                    f"{w_name}/zero_point",
                    f"{q}/zero_point",
                ],
                [out],
                domain="com.microsoft",
            )
        )
    used = {name for n in nodes for name in n.input}
    kept = [i for i in graph.initializer if i.name in used]
    new_graph = helper.make_graph(nodes, graph.name, graph.input, graph.output, kept + added)
    opsets = [*model.opset_import, helper.make_opsetid("com.microsoft", 1)]
    return helper.make_model(new_graph, opset_imports=opsets, ir_version=model.ir_version)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--onnx", type=Path, default=Path("model/detarnet-indoor.onnx"), help="the fp32 export")
    ap.add_argument("--calibration-set", default="train5", help="training shards (never validation ones)")
    ap.add_argument("--calibration-pairs", type=int, default=64)
    ap.add_argument("--suffix", default="-int8", help="the variant is <fp32 name><suffix>")
    ap.add_argument("--metrics", type=Path, help="validation metrics JSON (from evaluate.py) for the card")
    args = ap.parse_args()

    card = json.loads(args.onnx.with_suffix(".json").read_text())
    pairs = load_sets([args.calibration_set], limit=args.calibration_pairs)["correspondences"]
    fp32 = onnx.load(args.onnx)
    ranges = calibrate(fp32, pairs, card["input_centering"])
    name = card["name"] + args.suffix
    path = args.onnx.with_name(f"{name}.onnx")
    onnx.save(quantise(fp32, ranges), path)
    card |= {
        "name": name,
        "exported": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "onnx": path.name,
        "onnx_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "quantization": {
            "from": {"onnx": card["onnx"], "onnx_sha256": card["onnx_sha256"]},
            "scheme": "static int8: weights 7-bit in uint8 per matrix (symmetric, levels -63..63 "
            "around zero point 64, so no kernel saturates), activations int8 per tensor (min/max), "
            "MatMulIntegerToFloat",
            "quantized_matmuls": len(targets(fp32)),
            "calibration": {"set": args.calibration_set, "pairs": len(pairs)},
            "logit_tolerance": LOGIT_TOLERANCE,
        },
        "validation": json.loads(args.metrics.read_text()) if args.metrics else None,
    }
    path.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")
    print(f"wrote {path}, {path.with_suffix('.json')}; its golden pair is {card['golden']}")


if __name__ == "__main__":
    main()
