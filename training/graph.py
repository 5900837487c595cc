"""The ONNX graph of docs/design.md#contracts: writing it (the export and its surgery), running it
as serving runs it (`OnnxNetwork`), and reading a model's weights back out of it.

`export.py` writes a model with its card and golden file through `export_onnx`; `train.py`
fine-tunes a shipped model through `load_onnx_weights`; evaluation, the verifier, the golden
files and the benches run an export through `OnnxNetwork`.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import onnx
import onnx.numpy_helper
import onnxruntime as ort
import torch

from training.model import DetarNet, batch_norms

OPSET = 18


class OnnxNetwork:
    """Callable like DetarNet (centred [B, N, 6] -> translation, logits) over an onnxruntime session."""

    def __init__(self, path: Path, threads: int, spinning: bool = True):
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])

    def __call__(self, centred: torch.Tensor):
        t, logits = self.session.run(["translation", "logits"], {"correspondences": centred.numpy()})
        return torch.from_numpy(t), torch.from_numpy(logits)


def export_onnx(net: DetarNet, path: Path) -> None:
    net = net.eval()
    dummy = torch.randn(2, 256, 6)
    torch.onnx.export(
        net,
        (dummy,),
        str(path),
        input_names=["correspondences"],
        output_names=["translation", "logits"],
        dynamic_shapes={"correspondences": {0: torch.export.Dim("B"), 1: torch.export.Dim("N", min=3)}},
        opset_version=OPSET,
        dynamo=True,
        optimize=True,
        external_data=False,
    )
    model = onnx.load(str(path))
    share_layer_norm_scale(model)
    onnx.save(model, str(path))


def share_layer_norm_scale(model: onnx.ModelProto) -> None:
    """Points every LayerNormalization at one all-ones scale instead of one per node.

    Context normalisation has no affine part of its own (batch norm's follows it as a per-channel
    multiply-add), yet opset 18 requires a scale, so the exporter builds ones of length N for
    each of the 20 nodes: a Shape and an Expand apiece, 40 operators at about 6 us each on every
    request. They normalise tensors whose last axis is the same symbolic N (checked on the
    exporter's shapes), so the first one serves all; onnxruntime's own common-subexpression pass
    cannot see that, since their Shape inputs are different tensors. The one broadcast form of
    the scale onnxruntime has (per channel, [1, C, 1]) runs its generic path, measured 3x slower
    than this.
    """
    nodes = model.graph.node
    producer = {out: n for n in nodes for out in n.output}
    constants = {t.name: onnx.numpy_helper.to_array(t) for t in model.graph.initializer}
    for n in nodes:
        if n.op_type == "Constant":
            constants[n.output[0]] = onnx.numpy_helper.to_array(n.attribute[0].t)

    def is_ones_of_length_n(name: str) -> bool:
        expand = producer.get(name)
        if expand is None or expand.op_type != "Expand" or expand.input[0] not in constants:
            return False
        shape = producer.get(expand.input[1])
        return (
            shape is not None
            and shape.op_type == "Shape"
            and [a.i for a in shape.attribute if a.name == "start"] == [-1]
            and bool(np.all(constants[expand.input[0]] == 1))
        )

    def over_last_axis(n: onnx.NodeProto) -> bool:
        return all(a.i == -1 for a in n.attribute if a.name == "axis")

    values = [*model.graph.value_info, *model.graph.input, *model.graph.output]
    last_axis = {
        v.name: v.type.tensor_type.shape.dim[-1].dim_param for v in values if v.type.tensor_type.shape.dim
    }
    norms = [
        n
        for n in nodes
        if n.op_type == "LayerNormalization"
        and over_last_axis(n)
        and is_ones_of_length_n(n.input[1])
        and last_axis.get(n.input[0])
    ]
    norms = [n for n in norms if last_axis[n.input[0]] == last_axis[norms[0].input[0]]]
    for n in norms[1:]:
        n.input[1] = norms[0].input[1]
    while True:  # the Shape / Expand pairs nothing reads any more
        used = {i for n in nodes for i in n.input} | {o.name for o in model.graph.output}
        dead = [n for n in nodes if n.op_type in ("Expand", "Shape") and not set(n.output) & used]
        if not dead:
            return
        for n in dead:
            nodes.remove(n)


def load_onnx_weights(net: DetarNet, path: Path) -> float:
    """Loads an exported model's weights back into `net`: the inverse of `export_onnx`, so a
    shipped model can be fine-tuned (`TrainConfig.init_from`) without the checkpoint it came from.

    The export rewrites some parameters into anonymous constants (batch norm folded into a
    multiply-add, grouped weights masked), so which constant holds which parameter is found by
    exporting a probe: `net`'s architecture with distinct random values. Batch norm comes back
    as its folded map (running mean 0, running variance 1 - eps, weight and bias the folded scale
    and shift), the same function in eval mode only: fine-tune with frozen batch norm. The
    drift heads are training-only and not in the graph; they are zeroed, so they pull nothing
    until they have learnt. Returns the largest gap between `net`'s outputs and the model's on a
    random input; raises ValueError unless it is below 1e-3.
    """

    def initializers(model_path: Path) -> dict[str, np.ndarray]:
        return {i.name: onnx.numpy_helper.to_array(i) for i in onnx.load(str(model_path)).graph.initializer}

    def reset_batch_norm_statistics(module: DetarNet) -> None:
        """Running mean 0 and variance 1 - eps: eval-mode batch norm is then its own weight and
        bias as the folded scale and shift."""
        for bn in batch_norms(module):
            bn.running_mean.zero_()
            bn.running_var.fill_(1 - bn.eps)

    probe = DetarNet(net.cfg)
    with torch.no_grad():
        for p in probe.parameters():
            p.normal_()
        reset_batch_norm_statistics(probe)
    with tempfile.TemporaryDirectory() as tmp:
        export_onnx(probe, Path(tmp) / "probe.onnx")
        probe_values = initializers(Path(tmp) / "probe.onnx")
    shipped = initializers(path)

    state = net.state_dict()
    for name, p in probe.named_parameters():
        if name.startswith("drift_heads."):
            state[name] = torch.zeros_like(p)
            continue
        owner = probe.get_submodule(name.rpartition(".")[0])
        value = p.detach()
        if name.endswith("weight") and getattr(owner, "mask", None) is not None:
            value = value * owner.mask
        value = value.numpy()
        match = next(
            (
                (key, oriented.shape, transposed)
                for key, a in probe_values.items()
                if a.size == value.size and a.dtype == value.dtype
                for oriented, transposed in ((value, False), (value.T, True))
                if np.allclose(a.reshape(oriented.shape), oriented, 1e-6, 0)
            ),
            None,
        )
        if match is None:
            raise ValueError(f"{path}: no initializer holds {name}; is it this architecture's export?")
        key, shape, transposed = match
        if shipped.get(key) is None or shipped[key].size != value.size:
            raise ValueError(f"{path}: initializer {key} for {name} is missing or has another size")
        restored = shipped[key].reshape(shape)
        state[name] = torch.tensor(restored.T if transposed else restored)
    net.load_state_dict(state)
    with torch.no_grad():
        reset_batch_norm_statistics(net)

    x = np.random.default_rng(0).uniform(-2, 2, size=(2, 512, 6)).astype(np.float32)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    t, logits = session.run(["translation", "logits"], {"correspondences": x})
    was_training = net.training
    with torch.no_grad():
        t_ref, logits_ref = net.eval()(torch.from_numpy(x))
    net.train(was_training)
    gap = max(np.abs(t - t_ref.numpy()).max(), np.abs(logits - logits_ref.numpy()).max())
    if not gap < 1e-3:
        raise ValueError(f"{path}: the restored weights miss the model's outputs by {gap:.2g}")
    return float(gap)
