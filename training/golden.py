"""The golden files that pin the serving stack to the Python side (docs/design.md#contracts).

Each model's golden pair (`write_golden`: its network outputs and both estimators' answers),
the consensus estimator's hard pairs (`consensus.json`) and its twin pairs
(`twin-pairs.json`: generated held-out pairs with a shipped model's logits), and the
re-derivation of every stored consensus answer from the stored logits when the estimator alone
changes (`refresh_consensus_answers`). `python -m training.export` writes them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from training.consensus import consensus, evidence, inliers
from training.constructed import synthetic_pair, twin_box_pair
from training.datasets import load_sets
from training.free_space import Scene
from training.graph import OnnxNetwork
from training.meshes import _rotz
from training.model import register

GOLDEN_N = 512
# A model's golden pair lives beside it, `<model dir>/golden/<name>.json`, named by its card relative
# to the model directory: serving reads it at start-up. The estimator's own goldens are the tests'.
MODEL_GOLDEN_DIR = "golden"
CONSENSUS_GOLDEN = Path("tests/golden/consensus.json")
TWIN_GOLDEN = Path("tests/golden/twin-pairs.json")
FREE_SPACE_GOLDEN = Path("tests/golden/free-space.json")
# The held-out generated sets the twin check draws from (training/README.md says how each is made),
# how many pairs of each, and how many correspondences of each pair.
TWIN_SETS = {"hard-fragments": 10, "hard-gap50": 10, "paper-test": 10}
TWIN_N = 1280  # above the consensus's 1024 candidates, so that their selection is pinned too
INLIER_THRESHOLD_M = 0.1  # docs/design.md#data-protocol: labels at 0.1 m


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


def refresh_consensus_answers(model_dir: Path) -> list[Path]:
    """Re-derives every golden file's consensus answer from the logits it stores, for a change
    of the estimator alone: the network's outputs, and so the models, stay as they are."""
    paths = sorted((model_dir / MODEL_GOLDEN_DIR).glob("*.json"))
    for path in paths:
        golden = json.loads(path.read_text())
        golden.update(stored_consensus_answer(golden))
        path.write_text(json.dumps(golden))
    twin = TWIN_GOLDEN
    if twin.exists():
        golden = json.loads(twin.read_text())
        for case in golden["cases"]:
            case.update(stored_consensus_answer(case))
        twin.write_text(json.dumps(golden))
        paths.append(twin)
    return [*paths, write_consensus_golden()]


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
    correspondences: np.ndarray | None = None,
    threshold: float = INLIER_THRESHOLD_M,
) -> None:
    """`net`: an eval-mode DetarNet, or anything called like one (an OnnxNetwork on an export).
    The pair: `correspondences`, else the constructed pair every export shares, scaled with the
    model's inlier `threshold` (x6 for an outdoor model's 0.6 m), so that it has the same
    structure in threshold units at any scale and its answer is as well determined.
    Transforms must match to 1e-4; logits to `logit_tolerance`."""
    if correspondences is None:
        correspondences = synthetic_pair(GOLDEN_N, seed=7)[0] * np.float32(threshold / INLIER_THRESHOLD_M)
    corr = correspondences
    golden = {
        "model": name,
        "n": len(corr),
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


def write_consensus_golden() -> Path:
    CONSENSUS_GOLDEN.write_text(json.dumps(consensus_case()))
    return CONSENSUS_GOLDEN


def _grid(x, y, z) -> np.ndarray:
    return np.stack(np.meshgrid(x, y, z), -1).reshape(-1, 3)


def corner_room(step: float = 0.1) -> np.ndarray:
    """The surfaces of a room's corner on a `step` grid, seen from the origin: a floor 1 m below,
    a wall 4 m ahead, one 1.5 m to the left, and a box on the floor."""
    a, b, up = np.arange(1.0, 4.0, step), np.arange(-1.5, 1.5, step), np.arange(-1.0, 1.0, step)
    box = _grid([2.2], np.arange(-0.8, -0.2, step), np.arange(-1.0, -0.5, step))
    return np.concatenate([_grid(a, b, [-1.0]), _grid([4.0], b, up), _grid(a, [1.5], up), box])


def free_space_case() -> dict:
    """The free space (`training/free_space.py`, `core::clouds::free_space`) of two views of
    `corner_room` under the true motion and three wrong ones (a slide along the far wall, the
    scene turned 30 degrees about the vertical, the scene half a metre nearer), for the Rust
    twin to answer the same on the same voxels. The second sensor sits where the first was, in
    its own frame: a viewpoint other than the origin."""
    r, t = _rotz(np.radians(10.0)), np.array([0.3, -0.2, 0.05])
    room = corner_room()
    source = room[room[:, 1] < 1.0]  # the first view misses the far left; the second, the far right
    target = (room @ r.T + t)[room[:, 1] > -1.0]
    motions = {
        "true": (r, t),
        "slide": (r, t + r @ [0.0, 0.5, 0.0]),
        "turned": (r @ _rotz(np.radians(30.0)), t),
        "nearer": (r, t - r @ [0.5, 0.0, 0.0]),
    }
    viewpoints = ([0.0, 0.0, 0.0], t.tolist())
    voxel = 0.1  # corner_room's grid
    scene = Scene(source, target, voxel, *viewpoints)
    return {
        "source": source.tolist(),
        "target": target.tolist(),
        "voxel": voxel,
        "source_viewpoint": viewpoints[0],
        "target_viewpoint": viewpoints[1],
        "margin": INLIER_THRESHOLD_M,
        "cases": [
            {
                "motion": name,
                "rotation": rr.tolist(),
                "translation": tt.tolist(),
                "free_space": scene.contradicted(rr, tt, INLIER_THRESHOLD_M),
            }
            for name, (rr, tt) in motions.items()
        ],
    }


def write_free_space_golden() -> Path:
    FREE_SPACE_GOLDEN.write_text(json.dumps(free_space_case()))
    return FREE_SPACE_GOLDEN
