"""Export a DetarNet checkpoint to the ONNX contract of docs/design.md#contracts, with its card and golden file.

The card is the single place where serving learns how the model expects its input (centring,
thresholds) and how well it did on validation; the golden file pins the whole serving stack
(network, weighted SVD, un-centring) to PyTorch's answer.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnx.numpy_helper
import torch

from training.consensus import consensus, evidence, inliers
from training.constructed import synthetic_pair, twin_box_pair
from training.model import DEFAULT_CENTERING, DetarNet, ModelConfig, batch_norms, register

OPSET = 18
GOLDEN_N = 512
CONSENSUS_GOLDEN = Path("tests/golden/consensus.json")
TWIN_GOLDEN = Path("tests/golden/twin-pairs.json")
# The held-out generated sets the twin check draws from (training/README.md says how each is made),
# how many pairs of each, and how many correspondences of each pair.
TWIN_SETS = {"hard-fragments": 10, "hard-gap50": 10, "paper-test": 10}
TWIN_N = 1280  # above the consensus's 1024 candidates, so that their selection is pinned too
INLIER_THRESHOLD_M = 0.1  # docs/design.md#data-protocol: labels at 0.1 m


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
    import onnxruntime as ort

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


def consensus_answer(
    correspondences: np.ndarray,
    logits: np.ndarray,
    network: dict | None,
    threshold: float = INLIER_THRESHOLD_M,
) -> dict:
    """The service's default answer (the consensus estimator at the inlier `threshold`, with
    `network`'s rotation and translation as the network's hypothesis) for one pair, with its
    inliers and its source."""
    hypothesis = (
        None if network is None else (np.array(network["rotation"]), np.array(network["translation"]))
    )
    found = consensus(correspondences, logits, threshold, network=hypothesis)
    if found is None:
        raise ValueError("the pair has no proper triangle among its best correspondences")
    r, t = found.rotation, found.translation
    return {
        "rotation": r.tolist(),
        "translation": t.tolist(),
        "inliers": inliers(correspondences, r, t, threshold).tolist(),
        "source": found.source,
        "evidence": evidence(correspondences, logits, threshold, found, hypothesis),
    }


def solve(net, correspondences: np.ndarray, centering: str, threshold: float = INLIER_THRESHOLD_M) -> dict:
    """The reference answers for one pair, computed exactly as serving must compute them.

    Top level: the consensus estimator's answer; `network`: the paper's estimator (the
    network's translation, weighted SVD).
    """
    with torch.no_grad():
        out = register(net, torch.from_numpy(correspondences)[None], centering)
    logits = out["logits"][0].numpy()
    network = {"rotation": out["rotation"][0].tolist(), "translation": out["translation"][0].tolist()}
    return {
        "network_input": out["network_input"][0].tolist(),
        "network_translation": out["network_translation"][0].tolist(),
        "logits": logits.tolist(),
        **consensus_answer(correspondences, logits, network, threshold),
        "network": network,
    }


def refresh_consensus_answers(golden_dir: Path) -> list[Path]:
    """Re-derives every golden file's consensus answer from the logits it stores, for a change
    of the estimator alone: the network's outputs, and so the models, stay as they are."""
    fixed = (CONSENSUS_GOLDEN.name, TWIN_GOLDEN.name)
    paths = sorted(p for p in golden_dir.glob("*.json") if p.name not in fixed)
    for path in paths:
        golden = json.loads(path.read_text())
        golden.update(stored_consensus_answer(golden))
        path.write_text(json.dumps(golden))
    twin = golden_dir / TWIN_GOLDEN.name
    if twin.exists():
        golden = json.loads(twin.read_text())
        for case in golden["cases"]:
            case.update(stored_consensus_answer(case))
        twin.write_text(json.dumps(golden))
        paths.append(twin)
    return [*paths, write_consensus_golden(golden_dir)]


def stored_consensus_answer(stored: dict) -> dict:
    """`consensus_answer` for a golden pair from its stored correspondences, logits and network,
    at its stored inlier threshold (a twin case has none: the estimator's pins are at 0.1 m)."""
    corr = np.array(stored["correspondences"], np.float32)
    threshold = stored.get("inlier_threshold_m", INLIER_THRESHOLD_M)
    return consensus_answer(corr, np.array(stored["logits"], np.float32), stored["network"], threshold)


def twin_pairs(onnx_path: Path, sets: dict[str, int] = TWIN_SETS, n: int = TWIN_N) -> dict:
    """Generated held-out pairs, each with the logits and the network's own estimate that the
    model at `onnx_path` gives it under onnxruntime, as serving computes them, and the consensus
    answer: the Rust estimator must give the same answer on every one (`solver::tests`). The
    pairs are spread over each set, `n` correspondences of each taken by a seeded draw, so the
    file stays small while the pairs keep their real structure (fragments, wide gaps, few
    inliers); for the same reason coordinates are kept to 0.1 mm and the logits the estimator
    ranks by to 0.001 (ties then occur, and must break alike). Correctness is not asked: a pair
    the estimator gets wrong pins its answer too."""
    from training.datasets import load_sets
    from training.evaluate import OnnxNetwork  # evaluate imports this module

    net = OnnxNetwork(onnx_path, threads=1)
    card = json.loads(onnx_path.with_suffix(".json").read_text())
    cases = []
    for name, count in sets.items():
        data = load_sets([name])
        for index in np.linspace(0, len(data["labels"]) - 1, count).round().astype(int):
            rng = np.random.default_rng([n, int(index)])
            keep = np.sort(rng.choice(data["correspondences"].shape[1], size=n, replace=False))
            corr = data["correspondences"][index, keep].astype(np.float64).round(4).astype(np.float32)
            with torch.no_grad():
                out = register(net, torch.from_numpy(corr)[None], card["input_centering"])
            logits = out["logits"][0].numpy().astype(np.float64).round(3).astype(np.float32)
            network = {"rotation": out["rotation"][0].tolist(), "translation": out["translation"][0].tolist()}
            cases.append(
                {
                    "set": name,
                    "index": int(index),
                    "correspondences": [[round(float(v), 4) for v in row] for row in corr],
                    "logits": [round(float(v), 3) for v in logits],
                    "network": network,
                    **consensus_answer(corr, logits, network),
                }
            )
    return {
        "model": card["name"],
        "inlier_threshold_m": INLIER_THRESHOLD_M,
        "tolerance": 1e-6,
        "cases": cases,
    }


def write_golden(
    net,
    name: str,
    centering: str,
    path: Path,
    logit_tolerance: float = 1e-4,
    threshold: float = INLIER_THRESHOLD_M,
) -> None:
    """`net`: an eval-mode DetarNet, or anything called like one (an OnnxNetwork on an export).
    Transforms must match to 1e-4; logits to `logit_tolerance`. The constructed pair is scaled
    with the model's inlier `threshold` (x6 for an outdoor model's 0.6 m), so that it has the
    same structure in threshold units at any scale, and its answer is as well determined."""
    corr = synthetic_pair(GOLDEN_N, seed=7)[0] * np.float32(threshold / INLIER_THRESHOLD_M)
    golden = {
        "model": name,
        "n": GOLDEN_N,
        "input_centering": centering,
        "inlier_threshold_m": threshold,
        "correspondences": corr.tolist(),
        **solve(net, corr, centering, threshold),
        "tolerance": 1e-4,
        "logit_tolerance": logit_tolerance,
    }
    path.write_text(json.dumps(golden))


def consensus_case() -> dict:
    """Hard pairs for the consensus estimator alone. The model's golden pair is easy enough that
    most estimators agree on it; these pin the answers (R, t, the exact inliers) of the Rust twin
    and `training/consensus.py` to each other where the estimator has real work to do: 6%
    inliers with logits that only lean towards them and no network hypothesis; the twin-box
    scene with uninformative logits, where the network's hypothesis is the twin motion (well
    supported, wrong: the search's answer must win); and 7 inliers among 2560 that the logits
    rank last, so that the search never holds three of them and only the network's hypothesis
    (the truth, 3 cm off) can find them. Polishing converges, so they pin answers, not every
    intermediate step."""
    corr, r, t, labels = synthetic_pair(1024, seed=11, inlier_ratio=0.06)
    logits = (np.random.default_rng(11).normal(size=len(labels)) + labels).astype(np.float32)
    twins, r_twins, t_twins = twin_box_pair(seed=12)
    twin_logits = np.random.default_rng(12).normal(size=len(twins)).astype(np.float32)
    twin_motion = {
        "rotation": r_twins.tolist(),
        "translation": (t_twins + r_twins @ [2.0, 0.0, 0.0]).tolist(),
    }
    few, r_few, t_few, few_labels = synthetic_pair(2560, seed=13, inlier_ratio=0.003)
    few_logits = np.random.default_rng(13).normal(size=len(few_labels)).astype(np.float32)
    few_logits[few_labels > 0] = -10.0
    near_truth = {"rotation": r_few.tolist(), "translation": (t_few + [0.03, 0.0, 0.0]).tolist()}
    cases = [
        (corr, logits, r, t, None),
        (twins, twin_logits, r_twins, t_twins, twin_motion),
        (few, few_logits, r_few, t_few, near_truth),
    ]
    return {
        "inlier_threshold_m": INLIER_THRESHOLD_M,
        "tolerance": 1e-6,
        "cases": [
            {
                "correspondences": c.tolist(),
                "logits": lg.tolist(),
                "network": network,
                **consensus_answer(c, lg, network),
                "truth": {"rotation": rr.tolist(), "translation": tt.tolist()},
            }
            for c, lg, rr, tt, network in cases
        ],
    }


def write_consensus_golden(golden_dir: Path) -> Path:
    path = golden_dir / CONSENSUS_GOLDEN.name
    path.write_text(json.dumps(consensus_case()))
    return path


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
        help="only re-derive the golden files' consensus answers from their logits (estimator changes)",
    )
    ap.add_argument("--name", default="detarnet-indoor")
    ap.add_argument("--version", default="0.1.0")
    ap.add_argument("--model-dir", type=Path, default=Path("model"))
    ap.add_argument("--golden-dir", type=Path, default=Path("tests/golden"))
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
        path = args.golden_dir / TWIN_GOLDEN.name
        path.write_text(json.dumps(twin_pairs(args.twin_pairs)))
        print("wrote", path)
        return
    if args.refresh_consensus:
        print("rewrote", ", ".join(map(str, refresh_consensus_answers(args.golden_dir))))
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
    args.model_dir.mkdir(parents=True, exist_ok=True)
    args.golden_dir.mkdir(parents=True, exist_ok=True)
    onnx_path = args.model_dir / f"{args.name}.onnx"
    export_onnx(net, onnx_path)
    golden_path = args.golden_dir / f"{args.name}.json"
    write_golden(net, args.name, centering, golden_path, threshold=threshold)
    write_consensus_golden(args.golden_dir)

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
        "golden": str(golden_path),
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
