"""A few training steps lower the loss; the ONNX export matches PyTorch under onnxruntime."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from training import golden
from training.graph import export_onnx, load_onnx_weights
from training.model import DetarNet, ModelConfig, batch_norms
from training.train import TrainConfig, train, write_snapshot

SMALL = {"channels": 32, "cfd_layers": 2, "sca_blocks": 1}


def test_training_steps_lower_the_loss(synthetic_cache):
    cfg = TrainConfig(
        batch_size=8, n_train=128, steps=60, eval_every=30, align_warmup=0, val_pairs=16, model=SMALL, lr=3e-3
    )
    records = train(cfg, synthetic_cache / "runs" / "smoke")
    assert records[-1]["loss_loss"] < records[0]["loss_loss"]
    assert (synthetic_cache / "runs" / "smoke" / "best.pt").exists()
    # Resuming continues from the checkpoint instead of starting again.
    cfg.steps = 90
    assert [r["step"] for r in train(cfg, synthetic_cache / "runs" / "smoke")] == [90]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(0)
    net = DetarNet().eval()
    path = tmp_path_factory.mktemp("onnx") / "m.onnx"
    export_onnx(net, path)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    return net, ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"]), path


@pytest.mark.parametrize("b,n", [(1, 16), (2, 333), (1, 2560), (4, 1000)])
def test_onnx_matches_pytorch(exported, b, n):
    net, session, _ = exported
    x = np.random.default_rng(n).normal(size=(b, n, 6)).astype(np.float32)
    t, logits = session.run(["translation", "logits"], {"correspondences": x})
    with torch.no_grad():
        t_ref, logits_ref = net(torch.from_numpy(x))
    assert np.abs(t - t_ref.numpy()).max() < 1e-4
    assert np.abs(logits - logits_ref.numpy()).max() < 1e-4


def test_export_shares_one_layer_norm_scale(exported):
    # Every context normalisation reads the same all-ones scale; no Shape / Expand remains to
    # build one per node (graph.share_layer_norm_scale). The parity test above runs this graph.
    graph = onnx.load(str(exported[2])).graph
    norms = [n for n in graph.node if n.op_type == "LayerNormalization"]
    assert len(norms) == 20  # 2 per CFD layer, each over both clouds stacked
    scales = {n.input[1] for n in norms}
    assert len(scales) == 1
    assert sum(n.op_type == "Expand" and n.output[0] in scales for n in graph.node) == 1
    used = {i for n in graph.node for i in n.input} | {o.name for o in graph.output}
    assert all(set(n.output) & used for n in graph.node)  # the per-node builders are gone
    # Weighted sums as GEMV: the input's is the one Transpose.
    assert [n.input[0] for n in graph.node if n.op_type == "Transpose"] == ["correspondences"]


FP32_CARDS = sorted(
    p for p in Path("model").glob("*.json") if "quantization" not in json.loads(p.read_text())
)


@pytest.mark.parametrize("card_path", FP32_CARDS, ids=lambda p: p.stem)
def test_shipped_model_card_and_golden_agree(card_path):
    """Each committed fp32 model reproduces its own golden file under onnxruntime."""
    card = json.loads(card_path.read_text())
    golden = json.loads((card_path.parent / card["golden"]).read_text())
    session = ort.InferenceSession("model/" + card["onnx"], providers=["CPUExecutionProvider"])
    t, logits = session.run(None, {"correspondences": np.array([golden["network_input"]], np.float32)})
    assert np.abs(t[0] - golden["network_translation"]).max() < golden["tolerance"]
    assert np.abs(logits[0] - golden["logits"]).max() < golden["tolerance"]
    assert card["input_centering"] == golden["input_centering"]
    assert ModelConfig(**card["model_config"])  # the card's config builds a network


@pytest.fixture(scope="module")
def small_export(tmp_path_factory):
    """A small random network with non-trivial batch-norm statistics, exported."""
    torch.manual_seed(3)
    net = DetarNet(ModelConfig(**SMALL))
    with torch.no_grad():
        for bn in batch_norms(net):
            bn.weight.uniform_(0.5, 2.0)
            bn.bias.normal_()
            bn.running_mean.normal_()
            bn.running_var.uniform_(0.5, 2.0)
    path = tmp_path_factory.mktemp("small") / "small.onnx"
    export_onnx(net.eval(), path)
    return net, path


def test_exported_weights_load_back(small_export):
    original, path = small_export
    torch.manual_seed(4)
    restored = DetarNet(ModelConfig(**SMALL))
    assert load_onnx_weights(restored, path) < 1e-4
    x = torch.from_numpy(np.random.default_rng(5).normal(size=(2, 300, 6)).astype(np.float32))
    with torch.no_grad():
        for a, b in zip(original.eval()(x), restored.eval()(x), strict=True):
            assert (a - b).abs().max() < 1e-4
    with pytest.raises(ValueError):  # another architecture has no home in this graph
        load_onnx_weights(DetarNet(ModelConfig(**{**SMALL, "cfd_layers": 3})), path)


def test_fine_tuning_starts_from_an_exported_model(synthetic_cache, small_export):
    _, path = small_export
    cfg = TrainConfig(
        batch_size=8,
        n_train=128,
        steps=30,
        eval_every=30,
        align_warmup=0,
        val_pairs=16,
        model=SMALL,
        lr=3e-3,
        init_from=str(path),
        freeze_batch_norm=True,
    )
    records = train(cfg, synthetic_cache / "runs" / "fine-tune")
    assert [r["step"] for r in records] == [0, 30]  # the starting model is scored first
    state = torch.load(synthetic_cache / "runs" / "fine-tune" / "last.pt", weights_only=False)["model"]
    running_vars = [v for k, v in state.items() if k.endswith("running_var")]
    assert all(torch.allclose(v, torch.full_like(v, 1 - 1e-3)) for v in running_vars)  # frozen
    restored = DetarNet(ModelConfig(**SMALL))
    load_onnx_weights(restored, path)
    assert (state["embed.weight"] - restored.embed.weight).abs().max() > 0  # it trained


def test_a_run_resumes_on_another_machine_from_its_weights_only_snapshot(synthetic_cache, tmp_path):
    snapshot = tmp_path / "checkpoints" / "last.pt"
    cfg = TrainConfig(
        batch_size=8, n_train=128, steps=30, eval_every=30, align_warmup=0, val_pairs=16, model=SMALL,
        resume_from=str(snapshot),
    )  # fmt: skip
    first = synthetic_cache / "runs" / "here"
    assert [r["step"] for r in train(cfg, first)] == [30]  # no snapshot yet: a fresh start
    written = write_snapshot(first, snapshot)
    assert written["step"] == 30 and written["bytes"] < 1_000_000
    cfg.steps = 60
    elsewhere = synthetic_cache / "runs" / "elsewhere"  # a run folder without last.pt
    assert [r["step"] for r in train(cfg, elsewhere)] == [30, 60]  # the snapshot is scored first
    resumed = torch.load(elsewhere / "best.pt", weights_only=False)
    assert resumed["step"] in (30, 60)
    here = torch.load(first / "last.pt", weights_only=False)["model"]
    start = torch.load(snapshot, weights_only=True)["model"]
    assert all(torch.equal(here[k], start[k]) for k in here)


def test_an_outdoor_golden_pair_is_scaled_with_its_threshold(tmp_path):
    torch.manual_seed(0)
    net = DetarNet(ModelConfig(**SMALL)).eval()
    golden.write_golden(net, "m", "per_cloud_mean", tmp_path / "in.json")
    golden.write_golden(net, "m", "per_cloud_mean", tmp_path / "out.json", threshold=0.6)
    indoor, outdoor = (json.loads((tmp_path / f).read_text()) for f in ("in.json", "out.json"))
    assert outdoor["inlier_threshold_m"] == 0.6
    assert np.allclose(
        np.array(outdoor["correspondences"]), 6 * np.array(indoor["correspondences"]), rtol=1e-6
    )
    assert golden.stored_consensus_answer(outdoor)["inliers"] == outdoor["inliers"]
