"""The paper's registration metrics, exactly as docs/design.md#metrics defines them (numpy, batch-first)."""

from __future__ import annotations

import math

import numpy as np

RECALL_RE_DEG = 5.0
RECALL_TE_M = 0.15


def rotation_error_deg(r_gt: np.ndarray, r: np.ndarray) -> np.ndarray:
    """RE = arccos(clip((trace(R_gt^T R) - 1) / 2, -1, 1)) in degrees; [..., 3, 3] -> [...]."""
    trace = np.einsum("...ji,...ji->...", r_gt, r)
    return np.degrees(np.arccos(np.clip((trace - 1) / 2, -1, 1)))


def translation_error(t_gt: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.asarray(t) - np.asarray(t_gt), axis=-1)


def registered(re: np.ndarray, te: np.ndarray, te_max: float = RECALL_TE_M) -> np.ndarray:
    """Per pair: within (5 deg, 15 cm), or (5 deg, te_max); a NaN error is a miss."""
    return (np.asarray(re) < RECALL_RE_DEG) & (np.asarray(te) < te_max)


def paired_outcomes(a: np.ndarray, b: np.ndarray) -> dict:
    """How two methods differ on the same pairs: pairs only `a` registers, pairs only `b` does,
    and the two-sided sign test's p-value on those discordant pairs (exact binomial, p = 1/2).

    A recall difference is worth as much as its discordant pairs say; two noise seeds of the same
    estimator show how many pairs move with no change at all."""
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    only_a, only_b = int((a & ~b).sum()), int((b & ~a).sum())
    n, k = only_a + only_b, min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n if n else 1.0
    return {"only_first": only_a, "only_second": only_b, "sign_test_p": min(1.0, 2 * tail)}


def ranking_quality(logits: np.ndarray, labels: np.ndarray, top: int = 64, share_of: int = 512) -> dict:
    """How well logits [P, N] rank the labelled inliers [P, N] at the top, where the consensus
    takes its seeds and candidates: the mean share of inliers among the `top` best-scored
    correspondences (their base rate is the inlier ratio), and the mean share of a pair's inliers
    found among its `share_of` best-scored (pairs without inliers count as 0). Ties by index."""
    precision, found = [], []
    for lg, lab in zip(np.asarray(logits, np.float64), np.asarray(labels) > 0, strict=True):
        order = np.lexsort((np.arange(len(lg)), -lg))
        precision.append(lab[order[:top]].mean())
        found.append(lab[order[:share_of]].sum() / max(lab.sum(), 1))
    return {
        f"precision_at_{top}": float(np.mean(precision)),
        f"inliers_in_top_{share_of}": float(np.mean(found)),
    }


def summarize(re: np.ndarray, te: np.ndarray) -> dict:
    """Recall at (5 deg, 15 cm), MRE/MTE means and medians over all pairs, mAP (in percent)."""
    re, te = np.asarray(re, dtype=np.float64), np.asarray(te, dtype=np.float64)
    ok = registered(re, te)
    # A failed solve (NaN) counts as a miss and as a 180 deg / huge error, never silently dropped.
    re_f = np.where(np.isfinite(re), re, 180.0)
    te_f = np.where(np.isfinite(te), te, 1e3)
    ap = [np.mean((re_f < 0.1 * i) & (te_f < 0.003 * i)) for i in range(50)]
    return {
        "pairs": int(re.size),
        "recall": float(ok.mean()),
        "mre_deg": float(re_f.mean()),
        "mte_m": float(te_f.mean()),
        "median_re_deg": float(np.median(re_f)),
        "median_te_m": float(np.median(te_f)),
        "map": float(100 * np.mean(ap)),
    }
