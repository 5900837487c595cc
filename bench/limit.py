"""The network's compute-bound latency floor at each N, and the service's latency as a multiple of it.

    PYTHONPATH=. ~/.cache/detarnet/venv/bin/python bench/limit.py

FLOPs: every MatMul / Gemm of the shipped ONNX graph, with the shapes of one real run at that N
(each MatMul input is made a graph output, so the shapes are onnxruntime's own, not inferred);
2 FLOPs per multiply-add, B = 1. Elementwise ops (LayerNorm, BatchNorm, ReLU, ...) are left out,
so the floor is optimistic. Peak: the best of numpy, torch and a one-node onnxruntime graph on
the network's dominant GEMM, W[128x128] @ X[2 x 128 x N], fp32, with --threads threads, in the
graph's layout (wx) and transposed (xw: X[2N x 128] @ W, constant B); int8 the same with
onnxruntime MatMulInteger (uint8 A x int8 B, see gemm_graph) and torch._int_mm.
Floor = FLOPs / peak. The service's latency comes from bench/results/load.json if present.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import itertools
import json
import os
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import TensorProto, helper, numpy_helper

ROOT = Path(__file__).resolve().parent.parent


def session(model: onnx.ModelProto | bytes, threads: int) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    data = model if isinstance(model, bytes) else model.SerializeToString()
    return ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])


def matmul_flops(path: Path, n: int) -> int:
    model = onnx.load(str(path))
    weights = {t.name: list(t.dims) for t in model.graph.initializer}
    nodes = [node for node in model.graph.node if node.op_type in ("MatMul", "Gemm")]
    probes = sorted({i for node in nodes for i in node.input[:2] if i not in weights})
    known = {o.name for o in model.graph.output}
    model.graph.output.extend(helper.make_empty_tensor_value_info(p) for p in probes if p not in known)
    sess = session(model, 1)
    names = [o.name for o in sess.get_outputs()]
    x = np.random.default_rng(0).normal(size=(1, n, 6)).astype(np.float32)
    values = dict(zip(names, sess.run(None, {"correspondences": x}), strict=True))

    def shape(name: str) -> list[int]:
        return weights[name] if name in weights else list(values[name].shape)

    total = 0
    for node in nodes:
        a, b = shape(node.input[0]), shape(node.input[1])
        if node.op_type == "Gemm":
            trans_b = any(at.name == "transB" and at.i for at in node.attribute)
            total += 2 * a[0] * a[1] * (b[0] if trans_b else b[1])
        else:
            batch = int(np.prod(np.broadcast_shapes(tuple(a[:-2]), tuple(b[:-2]))))
            total += 2 * batch * a[-2] * a[-1] * b[-1]
    return total


def best_seconds(fn, repeats: int, budget_s: float) -> float:
    """Fastest of up to `repeats` calls (stops early after `budget_s`): peak, not typical."""
    fn()
    times, start = [], time.perf_counter()
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if time.perf_counter() - start > budget_s:
            break
    return min(times)


def gemm_graph(n: int, int8: bool, weight_first: bool) -> onnx.ModelProto:
    """One MatMul (MatMulInteger for int8): W[128x128] @ X[2 x 128 x n] as the network's graph has
    it (weight_first), or the transposed layout X[2n x 128] @ W, constant B, that MLAS packs.
    int8 is uint8 A times int8 B, the combination MLAS runs on VNNI / AMX (int8 A times uint8 B
    is ~30x slower here): so uint8 weights in `wx` (as training/quantize.py ships), uint8
    activations in `xw`."""
    rng = np.random.default_rng(0)
    if int8 and weight_first:
        w = numpy_helper.from_array(rng.integers(0, 255, (128, 128), dtype=np.uint8), "w")
        x_type, y_type, op = TensorProto.INT8, TensorProto.INT32, "MatMulInteger"
    elif int8:
        w = numpy_helper.from_array(rng.integers(-127, 127, (128, 128), dtype=np.int8), "w")
        x_type, y_type, op = TensorProto.UINT8, TensorProto.INT32, "MatMulInteger"
    else:
        w = numpy_helper.from_array(rng.normal(size=(128, 128)).astype(np.float32), "w")
        x_type, y_type, op = TensorProto.FLOAT, TensorProto.FLOAT, "MatMul"
    x = helper.make_tensor_value_info("x", x_type, [2, 128, n] if weight_first else [2 * n, 128])
    node = helper.make_node(op, ["w", "x"] if weight_first else ["x", "w"], ["y"])
    y = helper.make_tensor_value_info("y", y_type, None)
    graph = helper.make_graph([node], "gemm", [x], [y], initializer=[w])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=10)


def gemm_peaks(n: int, threads: int, repeats: int, budget_s: float) -> dict[str, float]:
    """GFLOP/s (GOP/s for int8) of the 2 x [128x128] @ [128 x n] products, by engine and layout."""
    flops = 2 * 2 * 128 * 128 * n
    rng = np.random.default_rng(1)
    w, x = rng.normal(size=(128, 128)).astype(np.float32), rng.normal(size=(2, 128, n)).astype(np.float32)
    x2 = np.ascontiguousarray(np.concatenate([x[0], x[1]], 1))  # one [128 x 2n] GEMM
    xt = np.ascontiguousarray(x2.T)  # [2n x 128]
    tw, tx = torch.from_numpy(w), torch.from_numpy(x2)
    xq = rng.integers(-127, 127, (2, 128, n), dtype=np.int8)
    xqt = np.ascontiguousarray(
        rng.integers(0, 255, (2, 128, n), dtype=np.uint8).transpose(0, 2, 1).reshape(2 * n, 128)
    )
    aq = torch.randint(-127, 127, (128, 128), dtype=torch.int8)
    bq = torch.randint(-127, 127, (128, 2 * n), dtype=torch.int8)
    ort_runs = {}
    for int8, first in itertools.product((False, True), (True, False)):
        sess = session(gemm_graph(n, int8, first), threads)
        feed = {"x": (xq if first else xqt) if int8 else (x if first else xt)}
        name = f"{'int8' if int8 else 'fp32'}_onnxruntime_{'wx' if first else 'xw'}"
        ort_runs[name] = lambda sess=sess, feed=feed: sess.run(None, feed)
    engines = {
        "fp32_numpy": lambda: w @ x2,
        "fp32_torch": lambda: torch.mm(tw, tx),
        **ort_runs,
        "int8_torch": lambda: torch._int_mm(aq, bq),
    }
    return {k: flops / best_seconds(fn, repeats, budget_s) / 1e9 for k, fn in engines.items()}


def service_p50(load_json: Path) -> dict[int, float]:
    if not load_json.exists():
        return {}
    points = json.loads(load_json.read_text())["points"]
    return {
        p["n"]: p["p50_ms"]
        for p in points
        if p["sweep"] == "size" and p["protocol"] == "http-json" and p["concurrency"] == 1 and p["p50_ms"]
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--onnx", type=Path, default=ROOT / "model" / "detarnet-indoor.onnx")
    ap.add_argument("--sizes", type=int, nargs="+", default=[512, 1024, 2560, 5000, 10000])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--budget-s", type=float, default=2.0, help="most seconds per engine per N")
    ap.add_argument("--load", type=Path, default=ROOT / "bench" / "results" / "load.json")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "limit.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    measured = service_p50(args.load)

    rows = []
    for n in args.sizes:
        flops = matmul_flops(args.onnx, n)
        peaks = gemm_peaks(n, args.threads, args.repeats, args.budget_s)
        fp32 = max(v for k, v in peaks.items() if k.startswith("fp32"))
        int8 = max(v for k, v in peaks.items() if k.startswith("int8"))
        row = {
            "n": n,
            "gflop": flops / 1e9,
            "peak_gflops": {k: round(v, 1) for k, v in peaks.items()},
            "floor_ms_fp32": 1e3 * flops / 1e9 / fp32,
            "floor_ms_int8": 1e3 * flops / 1e9 / int8,
            "service_http_json_p50_ms": measured.get(n),
        }
        if row["service_http_json_p50_ms"]:
            row["service_over_fp32_floor"] = row["service_http_json_p50_ms"] / row["floor_ms_fp32"]
        rows.append(row)
        print(
            f"N={n:<6d} {row['gflop']:6.2f} GFLOP  peak fp32 {fp32:6.1f} int8 {int8:6.1f} G/s  "
            f"floor fp32 {row['floor_ms_fp32']:7.2f} ms int8 {row['floor_ms_int8']:7.2f} ms  "
            f"service p50 {row['service_http_json_p50_ms'] or float('nan'):7.1f} ms  {peaks}",
            flush=True,
        )
    meta = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "threads": args.threads,
        "loadavg": os.getloadavg(),
        "training_done": Path("/tmp/training-done").exists(),
        "onnx": str(args.onnx),
        "onnx_sha256": hashlib.sha256(args.onnx.read_bytes()).hexdigest(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "sizes": rows}, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
