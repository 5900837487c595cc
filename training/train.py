"""Train DetarNet on correspondence shards: python -m training.train training/configs/indoor.json

One loop, no framework. Resumable: every evaluation writes `last.pt` (model, optimiser, step,
elapsed time, RNG state), and a restart with the same config continues from it. The best
checkpoint by validation recall (then mAP) is `best.pt`; selection never looks at training data.
Shards may still be arriving from a running generator: the training set is rescanned at each
evaluation, so training can start on the first shards.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from training import datasets, metrics
from training.consensus import consensus_or
from training.graph import load_onnx_weights
from training.meshes import random_rotation
from training.model import (
    DEFAULT_CENTERING,
    DetarNet,
    LossWeights,
    ModelConfig,
    batch_norms,
    centring_points,
    losses,
    register,
    total_loss,
)


@dataclass
class TrainConfig:
    name: str = "indoor"
    train_sets: list[str] = field(default_factory=lambda: ["train"])
    val_set: str = "val"
    model: dict = field(default_factory=dict)
    batch_size: int = 8
    n_train: int = 1024  # correspondences sampled per pair per step (all 2560 at validation)
    lr: float = 1e-3
    lr_final_fraction: float = 0.05  # cosine decay to lr * this
    steps: int = 6000
    align_warmup: int = 1000  # steps before l_align joins the loss
    eval_every: int = 250
    val_pairs: int = 512
    # Augmentation: the source cloud is rotated by a random rotation of angle up to this many
    # degrees with probability `rotate_prob`; real clients send clouds in arbitrary frames.
    rotate_max_deg: float = 60.0
    rotate_prob: float = 0.5
    input_centering: str = DEFAULT_CENTERING  # see model.centring_points; recorded in the model card
    inlier_threshold: float = 0.1  # metres: the consensus estimator's, as serving uses it
    # best.pt is chosen by recall then mAP of the service's default estimator ("consensus_") or
    # of the paper's ("")
    select_by: str = "consensus_"
    time_limit_min: float = 110.0
    threads: int = 2
    compile: bool = False  # torch.compile the training forward (about 1.3x faster on CPU here)
    seed: int = 0
    loss_weights: dict = field(default_factory=dict)
    # Fine-tuning: start from an exported model (ONNX, e.g. the shipped one) instead of random
    # weights when the run folder has no checkpoint yet. Its batch norms come back folded
    # (graph.load_onnx_weights), so they must stay frozen: running statistics fixed, scale
    # and shift still learnt.
    init_from: str = ""
    freeze_batch_norm: bool = False
    # A run that spans machines: a weights-only snapshot (`--snapshot`: the network, its step and
    # time, no optimiser state; a few hundred KB) committed to the repository, from which
    # a run folder without `last.pt` resumes; Adam's moments start afresh, the schedule goes on.
    resume_from: str = ""


def sample_batch(data: dict, cfg: TrainConfig, rng: np.random.Generator) -> dict[str, torch.Tensor]:
    """A training batch in the network's centred frame, with the GT mapped into that frame."""
    idx = rng.integers(len(data["labels"]), size=cfg.batch_size)
    n_all = data["labels"].shape[1]
    cols = np.stack([rng.choice(n_all, cfg.n_train, replace=False) for _ in idx])
    corr = data["correspondences"][idx[:, None], cols].astype(np.float64)
    labels = data["labels"][idx[:, None], cols]
    r = data["rotation"][idx].astype(np.float64)
    t = data["translation"][idx].astype(np.float64)

    q = np.stack([random_rotation(rng, np.radians(cfg.rotate_max_deg)) for _ in idx])
    q[rng.random(len(idx)) >= cfg.rotate_prob] = np.eye(3)
    corr[..., :3] = np.einsum("bij,bnj->bni", q, corr[..., :3])
    r = r @ q.transpose(0, 2, 1)  # y = R x = (R Q^T)(Q x)

    cx, cy = (c.numpy() for c in centring_points(torch.from_numpy(corr), cfg.input_centering))
    corr -= np.concatenate([cx, cy], -1)[:, None]
    t_centred = np.einsum("bij,bj->bi", r, cx) + t - cy  # y' = R x' + (R c_x + t - c_y)

    def to(a):
        return torch.from_numpy(np.ascontiguousarray(a)).float()

    return {
        "corr": to(corr),
        "labels": torch.from_numpy(labels.astype(np.float32)),
        "r": to(r),
        "t": to(t_centred),
    }


@torch.no_grad()
def evaluate(
    net: DetarNet, data: dict, device: str, centering: str, threshold: float, batch: int = 16
) -> dict:
    """Validation metrics of the paper's estimator, plus `consensus_*` of the service's default
    (training/consensus.py), which is what checkpoint selection uses."""
    net.eval()
    re, te, cre, cte, precision, recall_inl = [], [], [], [], [], []
    for s in range(0, len(data["labels"]), batch):
        corr = torch.from_numpy(data["correspondences"][s : s + batch]).float().to(device)
        out = register(net, corr, centering)
        r, t = out["rotation"].cpu().numpy(), out["translation"].cpu().numpy()
        logits = out["logits"].cpu().numpy()
        r_gt, t_gt = data["rotation"][s : s + batch], data["translation"][s : s + batch]
        re.append(metrics.rotation_error_deg(r_gt, r))
        te.append(metrics.translation_error(t_gt, t))
        pairs = zip(data["correspondences"][s : s + batch], logits, r, t, strict=True)
        r_c, t_c = zip(*(consensus_or(c, lg, threshold, ri, ti) for c, lg, ri, ti in pairs), strict=True)
        cre.append(metrics.rotation_error_deg(r_gt, np.array(r_c)))
        cte.append(metrics.translation_error(t_gt, np.array(t_c)))
        pred = logits > 0
        gt = data["labels"][s : s + batch] > 0
        precision.append((pred & gt).sum(1) / np.maximum(pred.sum(1), 1))
        recall_inl.append((pred & gt).sum(1) / np.maximum(gt.sum(1), 1))
    summary = metrics.summarize(np.concatenate(re), np.concatenate(te))
    for k, v in metrics.summarize(np.concatenate(cre), np.concatenate(cte)).items():
        summary[f"consensus_{k}"] = v
    summary["inlier_precision"] = float(np.concatenate(precision).mean())
    summary["inlier_recall"] = float(np.concatenate(recall_inl).mean())
    return summary


def lr_at(step: int, elapsed_s: float, cfg: TrainConfig) -> float:
    """Linear warm-up, then cosine decay over whichever budget runs out first: steps or time."""
    warm = min(1.0, (step + 1) / 100)
    progress = min(1.0, max(step / max(cfg.steps, 1), elapsed_s / (60 * cfg.time_limit_min)))
    cosine = cfg.lr_final_fraction + (1 - cfg.lr_final_fraction) * 0.5 * (1 + math.cos(math.pi * progress))
    return cfg.lr * warm * cosine


def set_training_mode(net: DetarNet, freeze_batch_norm: bool) -> None:
    net.train()
    if freeze_batch_norm:
        for bn in batch_norms(net):
            bn.eval()


def shard_count(names: list[str]) -> int:
    return sum(len(datasets.list_shards(datasets.set_dir(n))) for n in names)


def train(cfg: TrainConfig, out: Path) -> list[dict]:
    """Runs (or resumes) training into `out`; returns the validation records of this call."""
    out.mkdir(parents=True, exist_ok=True)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)

    net = DetarNet(ModelConfig(**cfg.model))
    last = out / "last.pt"
    snapshot = Path(cfg.resume_from) if cfg.resume_from and not last.exists() else None
    if snapshot is not None and not snapshot.exists():
        snapshot = None  # not written yet: the run's first stage
    fine_tune_start = bool(cfg.init_from) and not last.exists() and snapshot is None
    if fine_tune_start:
        gap = load_onnx_weights(net, Path(cfg.init_from))
        print(f"initialised from {cfg.init_from} (its outputs reproduced within {gap:.1g})")
    net = net.to(device)
    set_training_mode(net, cfg.freeze_batch_norm)
    forward = torch.compile(net) if cfg.compile else net  # shares net's parameters
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    weights = LossWeights(**cfg.loss_weights)
    rng = np.random.default_rng(cfg.seed)
    step, elapsed, best = 0, 0.0, (-1.0, -1.0)
    if last.exists():
        ckpt = torch.load(last, map_location=device, weights_only=False)
        net.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        step, elapsed, best = ckpt["step"], ckpt["elapsed_s"], tuple(ckpt["best"])
        # Scores on another validation set, input convention or estimator do not compare.
        if any(
            ckpt["train_config"].get(k, default) != getattr(cfg, k)
            for k, default in (("val_set", None), ("input_centering", None), ("select_by", ""))
        ):
            best = (-1.0, -1.0)
        rng.bit_generator.state = ckpt["rng"]
        print(f"resumed from {last} at step {step}")
    elif snapshot is not None:
        ckpt = torch.load(snapshot, map_location=device, weights_only=True)
        net.load_state_dict(ckpt["model"])
        # its weights compete for best.pt afresh: the best checkpoint stayed on the other machine
        step, elapsed = int(ckpt["step"]), float(ckpt["elapsed_s"])
        rng = np.random.default_rng([cfg.seed, step])
        print(f"resumed from the snapshot {snapshot} at step {step} (new optimiser state)")

    val = datasets.load_sets([cfg.val_set], limit=cfg.val_pairs)
    train_data, shards = datasets.load_sets(cfg.train_sets), shard_count(cfg.train_sets)
    log = (out / "log.jsonl").open("a")
    records = []
    started = time.time() - elapsed
    running: dict[str, float] = {}

    def validate_and_checkpoint() -> None:
        nonlocal best, running, train_data, shards
        summary = evaluate(net, val, device, cfg.input_centering, cfg.inlier_threshold)
        set_training_mode(net, cfg.freeze_batch_norm)
        record = {
            "step": step,
            "elapsed_s": round(time.time() - started, 1),
            "lr": opt.param_groups[0]["lr"],
            "train_pairs": len(train_data["labels"]),
            **{f"loss_{k}": v / cfg.eval_every for k, v in running.items()},
            **{f"val_{k}": v for k, v in summary.items()},
        }
        running = {}
        records.append(record)
        print(json.dumps(record), flush=True)
        log.write(json.dumps(record) + "\n")
        log.flush()
        state = {
            "model": net.state_dict(),
            "model_config": net.cfg.to_dict(),
            "train_config": asdict(cfg),
            "step": step,
            "data": {"train": cfg.train_sets, "val": cfg.val_set},
            "validation": summary,
        }
        score = (summary[f"{cfg.select_by}recall"], summary[f"{cfg.select_by}map"])
        if score > best:
            best = score
            torch.save(state, out / "best.pt")
        state.update(optimizer=opt.state_dict(), elapsed_s=time.time() - started, best=list(best))
        state["rng"] = rng.bit_generator.state
        torch.save(state, out / "last.tmp")
        os.replace(out / "last.tmp", last)
        if (count := shard_count(cfg.train_sets)) != shards:  # a running generator has added shards
            train_data, shards = datasets.load_sets(cfg.train_sets), count

    if fine_tune_start or snapshot is not None:  # the starting model competes for best.pt like any later step
        validate_and_checkpoint()
    while step < cfg.steps and time.time() - started < cfg.time_limit_min * 60:
        for group in opt.param_groups:
            group["lr"] = lr_at(step, time.time() - started, cfg)
        b = {k: v.to(device) for k, v in sample_batch(train_data, cfg, rng).items()}
        translation, logits, drift = forward(b["corr"], with_drift=True)
        parts = losses(
            b["corr"], b["labels"], b["r"], b["t"], translation, logits, drift, weights.cls_focal_gamma
        )
        loss = total_loss(parts, weights, align_on=step >= cfg.align_warmup)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None):
            torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            opt.step()
        for k in ("trans", "cls", "align", "drift"):
            running[k] = running.get(k, 0.0) + parts[k].item()
        running["loss"] = running.get("loss", 0.0) + loss.item()
        step += 1
        if step % 50 == 0:
            print(f"step {step} loss {loss.item():.3f} elapsed {time.time() - started:.0f}s", flush=True)
        if step % cfg.eval_every == 0 or step == cfg.steps:
            validate_and_checkpoint()
    print(f"done at step {step}; best val recall {best[0]:.3f}, mAP {best[1]:.1f}; checkpoints in {out}")
    return records


def write_snapshot(run: Path, path: Path) -> dict:
    """The weights-only snapshot of a run folder's `last.pt` that `resume_from` reads."""
    ckpt = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    small = {k: ckpt[k] for k in ("model", "step", "elapsed_s")}
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(small, path)
    return {"step": small["step"], "elapsed_s": small["elapsed_s"], "bytes": path.stat().st_size}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("config", type=Path)
    ap.add_argument("--out", type=Path, help="run folder (default: $DETARNET_CACHE/runs/<name>)")
    ap.add_argument("--steps", type=int, help="override the config's step count")
    ap.add_argument(
        "--snapshot", action="store_true", help="only write the run's weights-only snapshot to `resume_from`"
    )
    args = ap.parse_args()
    cfg = TrainConfig(**json.loads(args.config.read_text()))
    if args.steps is not None:
        cfg.steps = args.steps
    out = args.out or datasets.cache_dir() / "runs" / cfg.name
    if args.snapshot:
        if not cfg.resume_from:
            ap.error("--snapshot: the config names no resume_from")
        print(f"wrote {cfg.resume_from}: {write_snapshot(out, Path(cfg.resume_from))}")
        return
    train(cfg, out)


if __name__ == "__main__":
    main()
