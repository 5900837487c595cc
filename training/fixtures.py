"""Graphs that break on purpose, for the service's tests: `python -m training.fixtures`.

`tests/fixtures/nan-network/` holds a model with DetarNet's input and outputs whose logits are
`log(1000 + x0)`: finite for every source x coordinate above -1000 m, NaN below it. The service
must answer such a pair `valid: false`, reason `network_non_finite`, with no NaN on the wire.
Like every card, its card names a golden pair (`golden.json` beside it, written by
`golden.write_golden` through onnxruntime, as the exports' are): a pair spread over hundreds of metres
(`constructed.spread_pair`), finite everywhere, on which those logits rank every correspondence
apart, so the answer the service must give on it at start-up is the same on every CPU.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from training.constructed import spread_pair
from training.golden import write_golden
from training.graph import OPSET, OnnxNetwork

NAN_NETWORK = Path("tests/fixtures/nan-network")
NAN_BELOW_M = -1000.0
GOLDEN_N = 256


def nan_network() -> onnx.ModelProto:
    """logits = log(x0 - NAN_BELOW_M); translation = the mean of the target points."""
    constants = [
        numpy_helper.from_array(np.array(0, dtype=np.int64), "x0"),
        numpy_helper.from_array(np.array([3], dtype=np.int64), "target_start"),
        numpy_helper.from_array(np.array([6], dtype=np.int64), "target_end"),
        numpy_helper.from_array(np.array([2], dtype=np.int64), "channel_axis"),
        numpy_helper.from_array(np.array([1], dtype=np.int64), "point_axis"),
        numpy_helper.from_array(np.array(-NAN_BELOW_M, dtype=np.float32), "offset"),
    ]
    nodes = [
        helper.make_node("Gather", ["correspondences", "x0"], ["source_x"], axis=2),
        helper.make_node("Add", ["source_x", "offset"], ["shifted"]),
        helper.make_node("Log", ["shifted"], ["logits"]),
        helper.make_node(
            "Slice", ["correspondences", "target_start", "target_end", "channel_axis"], ["targets"]
        ),
        helper.make_node("ReduceMean", ["targets", "point_axis"], ["translation"], keepdims=0),
    ]
    graph = helper.make_graph(
        nodes,
        "nan_network",
        [helper.make_tensor_value_info("correspondences", TensorProto.FLOAT, ["B", "N", 6])],
        [
            helper.make_tensor_value_info("translation", TensorProto.FLOAT, ["B", 3]),
            helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["B", "N"]),
        ],
        constants,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = 8
    onnx.checker.check_model(model, full_check=True)
    return model


def write_nan_network(directory: Path = NAN_NETWORK) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    name = "nan-network"
    graph = directory / f"{name}.onnx"
    data = nan_network().SerializeToString()
    graph.write_bytes(data)
    golden = directory / "golden.json"
    pair = spread_pair(GOLDEN_N, seed=17)[0]
    write_golden(OnnxNetwork(graph, threads=1), name, "none", golden, correspondences=pair)
    card = {
        "name": name,
        "version": "0.0.0",
        "description": f"test fixture: logits log(x0 + {-NAN_BELOW_M:g}), NaN for x0 below {NAN_BELOW_M:g} m",
        "onnx": graph.name,
        "onnx_sha256": hashlib.sha256(data).hexdigest(),
        "opset": OPSET,
        "input_centering": "none",
        "inlier_threshold_m": 0.1,
        # Resolved against the folder above the model directory, as a shipped card's is.
        "golden": golden.name,
    }
    card_path = directory / f"{name}.json"
    card_path.write_text(json.dumps(card, indent=2) + "\n")
    return [graph, card_path, golden]


if __name__ == "__main__":
    for path in write_nan_network():
        print(path)
