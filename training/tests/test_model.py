"""The network's shapes, the weighted SVD, and the losses' zeros."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.constructed import synthetic_pair
from training.meshes import random_rotation
from training.model import CENTERINGS, DetarNet, ModelConfig, losses, register, weighted_rotation

SMALL = ModelConfig(channels=32, cfd_layers=3, sca_blocks=2)


@pytest.mark.parametrize("b,n", [(1, 8), (2, 100), (3, 257)])
@pytest.mark.parametrize("variant", [{}, {"delta_pooling": "mean", "ceu_branches": "feature"}])
def test_shapes_for_any_batch_and_n(b, n, variant):
    net = DetarNet(ModelConfig(**{**SMALL.to_dict(), **variant})).train()
    t, logits, drift = net(torch.randn(b, n, 6), with_drift=True)
    assert t.shape == (b, 3) and logits.shape == (b, n) and drift.shape == (b, SMALL.cfd_layers, 3)
    net.eval()
    t, logits = net(torch.randn(b, n, 6))
    assert t.shape == (b, 3) and logits.shape == (b, n)


def test_default_size_matches_design():
    params = sum(p.numel() for p in DetarNet().parameters())
    assert 0.8e6 < params < 1.2e6  # the paper's network: about 1 M parameters


def test_weighted_svd_recovers_rotation_from_clean_weighted_data():
    rng = np.random.default_rng(0)
    r = torch.from_numpy(np.stack([random_rotation(rng) for _ in range(4)])).float()
    x = torch.randn(4, 50, 3)
    y = torch.einsum("bij,bnj->bni", r, x)
    w = torch.rand(4, 50)
    y_noisy = y.clone()
    y_noisy[:, :20] += 5 * torch.randn(4, 20, 3)  # gross outliers with zero weight
    w[:, :20] = 0
    assert torch.allclose(weighted_rotation(x, y_noisy, w), r, atol=1e-5)


def test_weighted_svd_fixes_the_reflection():
    """Planar-ish noisy data where the unconstrained SVD optimum is a reflection."""
    x = torch.tensor([[[1.0, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 0.01]]])
    y = x.clone()
    y[..., 2] = -y[..., 2]  # mirror through the plane: best orthogonal map has det -1
    h = torch.einsum("bni,bnj->bij", y, x)[0].double()
    u, _, vh = torch.linalg.svd(h)
    assert torch.linalg.det(u @ vh) < 0  # plain U V^T would be a reflection
    r = weighted_rotation(x, y, torch.ones(1, 5))[0]
    assert torch.allclose(r @ r.T, torch.eye(3), atol=1e-6)
    assert torch.det(r) == pytest.approx(1.0, abs=1e-6)


def test_weighted_svd_is_finite_with_zero_weights():
    r = weighted_rotation(torch.randn(1, 10, 3), torch.randn(1, 10, 3), torch.zeros(1, 10))
    assert torch.isfinite(r).all()


def test_losses_are_zero_at_the_ground_truth():
    corr, r, t, labels = synthetic_pair(200, seed=3, inlier_ratio=0.5)
    corr, labels = torch.from_numpy(corr)[None], torch.from_numpy(labels)[None]
    r, t = torch.from_numpy(r).float()[None], torch.from_numpy(t).float()[None]
    # Noise-free inliers so the alignment residual is exactly zero.
    x = corr[..., :3]
    y = torch.where(labels[..., None].bool(), torch.einsum("bij,bnj->bni", r, x) + t[:, None], corr[..., 3:])
    corr = torch.cat([x, y], -1)
    logits = torch.where(labels.bool(), 30.0, -30.0)  # confident and right
    drift = t[:, None].expand(1, 4, 3)
    parts = losses(corr, labels, r, t, t.clone(), logits, drift)
    for k in ("trans", "cls", "align", "drift"):
        assert parts[k].item() == pytest.approx(0.0, abs=1e-5), k


def test_register_recovers_pose_from_perfect_logits():
    """The serving pipeline (centre, SVD, un-centre) with an oracle network is exact."""
    corr, r, t, labels = synthetic_pair(300, seed=4)

    class Oracle(torch.nn.Module):
        def forward(self, centred):
            x, y = centred[..., :3].double(), centred[..., 3:].double()
            m = torch.from_numpy(labels).bool()
            t_c = (y[0][m] - x[0][m] @ torch.from_numpy(r).T).mean(0)  # t' in whatever frame
            return t_c[None].float(), torch.where(m, 20.0, -20.0)[None]

    for centering in CENTERINGS:
        out = register(Oracle(), torch.from_numpy(corr)[None], centering)
        assert np.allclose(out["rotation"][0].numpy(), r, atol=2e-3), centering
        assert np.allclose(out["translation"][0].numpy(), t, atol=1e-2), centering


def test_focal_classification_loss_weights_the_hardest_outliers():
    labels = torch.tensor([[1.0, 1.0, 0.0, 0.0, 0.0, 0.0]])
    logits = torch.tensor([[3.0, 2.0, -4.0, -4.0, -4.0, 2.5]])  # the last outlier is scored high
    corr, r, t = torch.randn(1, 6, 6), torch.eye(3)[None], torch.zeros(1, 3)
    drift = torch.zeros(1, 4, 3)

    def cls(gamma):
        return losses(corr, labels, r, t, t, logits, drift, gamma)["cls"].item()

    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, labels, reduction="none")[0]
    assert cls(0.0) == pytest.approx(0.5 * bce[:2].mean().item() + 0.5 * bce[2:].mean().item())
    # With gamma the outlier term moves towards the hard outlier's own loss, the largest of them.
    assert bce[5].item() > cls(2.0) > cls(0.0)
