"""DetarNet (AAAI 2022) as fixed by DESIGN.md section 1, plus the weighted SVD and the losses.

Layout choice: features are [batch, channels, N] with N innermost, and both clouds are stacked
on the batch axis ([source batch; target batch]) so the Siamese weights run once. That makes
every 1x1 convolution a plain MatMul over a contiguous N axis and context normalisation a
LayerNormalization over the last axis, which onnxruntime runs as one fused kernel. The ONNX
graph (export.py) is this module in eval mode, so training and serving share one definition.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

CN_EPS = 1e-3


@dataclass
class ModelConfig:
    channels: int = 128
    cfd_layers: int = 10  # K
    sca_blocks: int = 4  # M
    translation_hidden: int = 256
    attention_reduction: int = 4  # ChannelAtt: C -> C/4 -> C
    attention_groups: int = 8
    # "weighted" is the paper's global interaction; "mean" is the released code's plain mean.
    delta_pooling: str = "weighted"
    # "both" is the paper's CEU (coordinate + feature branch); "feature" is the released code's.
    ceu_branches: str = "both"

    def to_dict(self) -> dict:
        return asdict(self)


class Conv1x1(nn.Module):
    """A pointwise convolution written as MatMul so the exported graph is a single GEMM."""

    def __init__(self, c_in: int, c_out: int, groups: int = 1):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(c_out, c_in))
        self.bias = nn.Parameter(torch.zeros(c_out))
        if groups > 1:
            # Grouped convolution as a block-diagonal dense matrix: the mask folds into the
            # weight at export, and these matrices are too small for the zeros to matter.
            mask = torch.block_diag(*[torch.ones(c_out // groups, c_in // groups)] * groups)
            self.register_buffer("mask", mask, persistent=False)
        else:
            self.mask = None
        nn.init.kaiming_uniform_(self.weight, a=5**0.5)
        bound = 1 / (c_in / groups) ** 0.5
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.weight if self.mask is None else self.weight * self.mask
        if torch.onnx.is_in_onnx_export():
            # Broadcast MatMul: onnxruntime runs it as a batched GEMM without copies.
            return torch.matmul(w, x) + self.bias[:, None]
        # In eager PyTorch the broadcast matmul copies x; baddbmm over an expanded view does not.
        return torch.baddbmm(self.bias[None, :, None], w.expand(x.shape[0], -1, -1), x)


def context_norm(f: torch.Tensor) -> torch.Tensor:
    """Per sample, per channel: (f - mean_N) / sqrt(var_N + eps), biased variance."""
    return F.layer_norm(f, f.shape[-1:], eps=CN_EPS)


class CNBlock(nn.Module):
    """f + [conv -> CN -> BN -> ReLU] x 2, the CN-Net / 3DRegNet residual block."""

    def __init__(self, c: int):
        super().__init__()
        self.conv1, self.conv2 = Conv1x1(c, c), Conv1x1(c, c)
        self.bn1 = nn.BatchNorm1d(c, eps=CN_EPS)
        self.bn2 = nn.BatchNorm1d(c, eps=CN_EPS)

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.bn1(context_norm(self.conv1(f))))
        h = F.relu(self.bn2(context_norm(self.conv2(h))))
        return f + h


class CFDLayer(nn.Module):
    """One coarse-to-fine drift step: shared CN block, weighted global interaction, drift."""

    def __init__(self, c: int, pooling: str):
        super().__init__()
        self.block = CNBlock(c)
        self.pooling = pooling
        if pooling == "weighted":
            self.weight_conv = Conv1x1(c, 1)
        elif pooling != "mean":
            raise ValueError(f"unknown delta_pooling {pooling!r}")

    def forward(self, f: torch.Tensor, batch: int):
        f = self.block(f)
        fx, fy = f[:batch], f[batch:]
        diff = fy - fx
        if self.pooling == "weighted":
            w = torch.sigmoid(self.weight_conv(diff))  # [B, 1, N]
            delta = (w * diff).sum(-1) / (w.sum(-1) + 1e-6)
        else:
            delta = diff.mean(-1)
        fx = fx + delta[..., None]
        return torch.cat([fx, fy], 0), delta, fy - fx


class ChannelAttention(nn.Module):
    """Instance-unique channel attention: u_i * sigmoid(G2(ReLU(G1(u_i)))) per correspondence."""

    def __init__(self, c: int, reduction: int, groups: int):
        super().__init__()
        self.g1 = Conv1x1(c, c // reduction, groups)
        self.g2 = Conv1x1(c // reduction, c, groups)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        return u * torch.sigmoid(self.g2(F.relu(self.g1(u))))


class SCAUnit(nn.Module):
    """h(u) = ChannelAtt(ReLU(BN(WeightedCN(conv(u)))))."""

    def __init__(self, cfg: ModelConfig):
        c = cfg.channels
        super().__init__()
        self.conv = Conv1x1(c, c)
        self.attention_logit = Conv1x1(c, 1)
        self.bn = nn.BatchNorm1d(c, eps=CN_EPS)
        self.channel_att = ChannelAttention(c, cfg.attention_reduction, cfg.attention_groups)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        u = self.conv(u)
        a = torch.softmax(self.attention_logit(u), dim=-1)  # [B, 1, N]
        mu = (a * u).sum(-1, keepdim=True)
        centred = u - mu
        var = (a * centred * centred).sum(-1, keepdim=True)
        u = centred / torch.sqrt(var + CN_EPS)
        return self.channel_att(F.relu(self.bn(u)))


class SCABlock(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.h1, self.h2 = SCAUnit(cfg), SCAUnit(cfg)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return z + self.h2(self.h1(z))


class DetarNet(nn.Module):
    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        c, k = cfg.channels, cfg.cfd_layers
        self.embed = Conv1x1(3, c)
        self.cfd = nn.ModuleList([CFDLayer(c, cfg.delta_pooling) for _ in range(k)])
        self.drift_heads = nn.ModuleList([nn.Linear(c, 3) for _ in range(k)])
        self.translation_mlp = nn.Sequential(
            nn.Linear(k * c, cfg.translation_hidden), nn.ReLU(), nn.Linear(cfg.translation_hidden, 3)
        )
        if cfg.ceu_branches == "both":
            self.coord_mlp = nn.Sequential(Conv1x1(6, c), nn.ReLU(), Conv1x1(c, c))
            self.fuse = Conv1x1(2 * c, c)
        elif cfg.ceu_branches != "feature":
            raise ValueError(f"unknown ceu_branches {cfg.ceu_branches!r}")
        self.sca = nn.Sequential(*[SCABlock(cfg) for _ in range(cfg.sca_blocks)])
        self.head = Conv1x1(c, 1)

    def forward(self, correspondences: torch.Tensor, with_drift: bool = False):
        """correspondences [B, N, 6] (x then y) -> translation [B, 3], logits [B, N].

        With `with_drift` also returns the K intermediate translations [B, K, 3] (drift loss).
        """
        batch = correspondences.shape[0]
        pts = correspondences.transpose(1, 2)  # [B, 6, N]
        x, y = pts[:, :3], pts[:, 3:]
        f = self.embed(torch.cat([x, y], 0))  # [2B, C, N]
        deltas, diffs = [], []
        for layer in self.cfd:
            f, delta, diff = layer(f, batch)
            deltas.append(delta)
            diffs.append(diff)
        translation = self.translation_mlp(torch.cat(deltas, -1))

        feature = torch.stack(diffs, 0).amax(0)  # element-wise max over the K layers
        if self.cfg.ceu_branches == "both":
            # The coordinate branch sees y - t with t detached: the classifier should not
            # pull the translation estimate, which has its own loss (the "decoupling").
            coords = torch.cat([x, y - translation.detach()[..., None]], 1)
            z = self.fuse(torch.cat([self.coord_mlp(coords), feature], 1))
        else:
            z = feature
        logits = self.head(self.sca(z))[:, 0]
        if not with_drift:
            return translation, logits
        cumulative = torch.cumsum(torch.stack(deltas, 1), 1)  # [B, K, C]
        drift = torch.stack([head(cumulative[:, i]) for i, head in enumerate(self.drift_heads)], 1)
        return translation, logits, drift


def inlier_weights(logits: torch.Tensor) -> torch.Tensor:
    return torch.tanh(F.relu(logits))


def weighted_rotation(x: torch.Tensor, y: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """argmin_R sum_i w_i |R x_i - y_i|^2 over rotations (Kabsch with the reflection fix).

    x, y [B, N, 3] (y already has the translation removed), w [B, N] -> R [B, 3, 3].
    Solved in float64: the SVD's backward divides by differences of singular values.
    """
    x64, y64, w64 = x.double(), y.double(), w.double()
    h = torch.einsum("bn,bni,bnj->bij", w64, y64, x64)
    h = h + 1e-9 * torch.eye(3, dtype=h.dtype, device=h.device)  # keeps the SVD defined at w = 0
    u, _, vh = torch.linalg.svd(h)
    sign = torch.sign(torch.linalg.det(u @ vh))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    d = torch.diag_embed(torch.stack([torch.ones_like(sign), torch.ones_like(sign), sign], -1))
    return (u @ d @ vh).to(x.dtype)


CENTERINGS = ("per_cloud_mean", "mean_of_both_clouds", "none")


def centring_points(correspondences: torch.Tensor, mode: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The points (c_x, c_y) [B, 3] the source and target clouds are shifted by (ARCHITECTURE.md).

    "per_cloud_mean" centres each cloud on its own mean, so the network's translation is only
    the residual offset between the clouds; "mean_of_both_clouds" shifts both by one common
    point, which leaves R c - c (metres for a cloud metres from its origin) inside t'.
    """
    x, y = correspondences[..., :3], correspondences[..., 3:]
    if mode == "per_cloud_mean":
        return x.mean(1), y.mean(1)
    if mode == "mean_of_both_clouds":
        c = 0.5 * (x.mean(1) + y.mean(1))
        return c, c
    if mode == "none":
        return torch.zeros_like(x[:, 0]), torch.zeros_like(y[:, 0])
    raise ValueError(f"unknown input_centering {mode!r}")


@dataclass
class LossWeights:
    trans: float = 2.0
    cls: float = 1.0
    align: float = 1.0
    drift: float = 0.05


def losses(
    correspondences: torch.Tensor,
    labels: torch.Tensor,
    r_gt: torch.Tensor,
    t_gt: torch.Tensor,
    translation: torch.Tensor,
    logits: torch.Tensor,
    drift: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """The paper's four losses (DESIGN.md section 2), each averaged over the batch.

    All inputs are in the network's (centred) frame; labels [B, N] in {0, 1}.
    """
    x, y = correspondences[..., :3], correspondences[..., 3:]
    m = labels.to(x.dtype)
    n = x.shape[1]

    l_trans = (translation - t_gt).norm(dim=-1).mean()

    bce = F.binary_cross_entropy_with_logits(logits, m, reduction="none")
    pos = (bce * m).sum(1) / m.sum(1).clamp(min=1)
    neg = (bce * (1 - m)).sum(1) / (1 - m).sum(1).clamp(min=1)
    l_cls = (0.5 * pos + 0.5 * neg).mean()

    r = weighted_rotation(x, y - translation[:, None], inlier_weights(logits))
    aligned = torch.einsum("bij,bnj->bni", r, x) + translation[:, None]
    l_align = ((y - aligned).norm(dim=-1) * m).sum(1).div(n).mean()

    x_gt = torch.einsum("bij,bnj->bni", r_gt, x)  # [B, N, 3]
    drift_res = (y[:, None] - x_gt[:, None] - drift[:, :, None]).norm(dim=-1)  # [B, K, N]
    l_drift = (drift_res * m[:, None]).sum(-1).div(n).mean()
    return {"trans": l_trans, "cls": l_cls, "align": l_align, "drift": l_drift, "rotation": r}


def total_loss(parts: dict[str, torch.Tensor], w: LossWeights, align_on: bool) -> torch.Tensor:
    loss = w.trans * parts["trans"] + w.cls * parts["cls"] + w.drift * parts["drift"]
    if align_on:
        loss = loss + w.align * parts["align"]
    return loss


def register(net, correspondences: torch.Tensor, centering: str) -> dict[str, torch.Tensor]:
    """The full pipeline serving runs: centre, network, weighted SVD, un-centre.

    correspondences [B, N, 6] in the caller's frame -> rotation [B, 3, 3], translation [B, 3]
    (y ≈ R x + t), logits [B, N], plus the centred network input and raw network translation.
    With x' = x - c_x and y' = y - c_y the network sees y' ≈ R x' + t', so t = t' + c_y - R c_x.
    """
    cx, cy = centring_points(correspondences, centering)
    centred = correspondences - torch.cat([cx, cy], -1)[:, None]
    t_net, logits = net(centred)
    r = weighted_rotation(centred[..., :3], centred[..., 3:] - t_net[:, None], inlier_weights(logits))
    t = t_net + cy - torch.einsum("bij,bj->bi", r, cx)
    return {
        "rotation": r,
        "translation": t,
        "logits": logits,
        "network_input": centred,
        "network_translation": t_net,
    }
