"""The static int8 variant: which products it quantises, how close it stays to fp32, and the
shipped variant against its golden file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from training import quantize
from training.constructed import synthetic_pair
from training.graph import export_onnx
from training.model import DetarNet


def test_activation_range_maps_onto_int8_with_zero_exact():
    scale, zero = quantize.activation_quantisation(-0.5, 2.0)
    assert round(-0.5 / scale) + zero == -128
    assert round(2.0 / scale) + zero == 127
    scale, zero = quantize.activation_quantisation(0.0, 3.0)  # after a ReLU
    assert zero == -128 and scale == pytest.approx(3.0 / 255)


def test_weight_levels_are_symmetric_around_the_zero_point():
    w = np.array([[0.5, -1.0], [0.25, 0.0]])
    levels, scale = quantize.weight_quantisation(w)
    assert levels.dtype == np.uint8
    assert scale == pytest.approx(1.0 / quantize.WEIGHT_LEVELS)
    np.testing.assert_allclose((levels.astype(float) - quantize.WEIGHT_ZERO_POINT) * scale, w, atol=scale / 2)


def test_weight_bytes_cannot_saturate_a_16_bit_pair_sum():
    # vpmaddubsw (x86 without VNNI) adds two uint8 x int8 products in a signed 16-bit lane.
    w = np.random.default_rng(0).normal(size=(64, 64))
    levels, _ = quantize.weight_quantisation(w)
    assert levels.max() <= 127 and 2 * int(levels.max()) * 128 <= 32767


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("int8") / "m.onnx"
    export_onnx(DetarNet().eval(), path)
    fp32 = onnx.load(path)
    pairs = np.stack([synthetic_pair(512, seed=s)[0] for s in range(4)])
    int8 = quantize.quantise(fp32, quantize.calibrate(fp32, pairs, "per_cloud_mean"))
    return fp32, int8


def test_every_large_weight_product_is_quantised_and_nothing_else(both):
    fp32, int8 = both
    ops = [n.op_type for n in int8.graph.node]
    assert ops.count("MatMulIntegerToFloat") == len(quantize.targets(fp32)) > 40
    assert quantize.targets(int8) == []  # no fp32 W @ x of 32+ rows and columns is left
    assert ops.count("MatMul") == [n.op_type for n in fp32.graph.node].count("MatMul") - ops.count(
        "MatMulIntegerToFloat"
    )
    weights = {i.name: i for i in int8.graph.initializer}
    assert all(
        weights[n.input[0]].data_type == onnx.TensorProto.UINT8
        for n in int8.graph.node
        if n.op_type == "MatMulIntegerToFloat"
    )


def test_int8_outputs_follow_fp32(both):
    fp32, int8 = both
    x = quantize.centred(synthetic_pair(1000, seed=9)[0], "per_cloud_mean")
    run = [
        ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(
            None, {"correspondences": x}
        )
        for m in (fp32, int8)
    ]
    (t32, l32), (t8, l8) = run
    assert np.corrcoef(l32[0], l8[0])[0, 1] > 0.99
    assert np.abs(t8 - t32).max() < 0.05 * max(1.0, np.abs(t32).max())


INT8_CARDS = sorted(p for p in Path("model").glob("*.json") if "quantization" in json.loads(p.read_text()))


@pytest.mark.parametrize("card_path", INT8_CARDS, ids=lambda p: p.stem)
def test_shipped_int8_variant_follows_its_fp32_source_on_the_golden_pair(card_path):
    # The golden file is the fp32 source's; the answer (R, t, inliers) is checked against it by
    # the Rust integration test, through the service.
    card = json.loads(card_path.read_text())
    source = card["quantization"]["from"]
    source_card = json.loads((card_path.parent / source["onnx"]).with_suffix(".json").read_text())
    assert source["onnx_sha256"] == source_card["onnx_sha256"]
    assert card["golden"] == source_card["golden"]
    # Its answers are judged as its source's are: held to that source's answers, it carries that
    # source's verifiers rather than fits of its own.
    for section in ("verifier", "scans_verifier"):
        assert card.get(section) == source_card.get(section), section
    golden = json.loads((card_path.parent / card["golden"]).read_text())
    session = ort.InferenceSession(str(card_path.parent / card["onnx"]), providers=["CPUExecutionProvider"])
    t, logits = session.run(None, {"correspondences": np.array([golden["network_input"]], np.float32)})
    assert np.abs(logits[0] - golden["logits"]).max() <= card["quantization"]["logit_tolerance"]
    assert np.abs(t[0] - golden["network_translation"]).max() < 0.05
