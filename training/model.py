"""DetarNet (AAAI 2022) as docs/design.md#network describes it, plus the weighted SVD and the losses.

Layout choice: features are [batch, channels, N] with N innermost, so every 1x1 convolution is
a MatMul over a contiguous N axis and every reduction over N (context normalisation, weighted
pooling) reads contiguous memory. The two clouds run through the Siamese layers as one batch,
source then target stacked on the batch axis ([2B, C, N]), so each shared layer is one operator
in the exported graph rather than two: 511 nodes instead of 574, ~17% less time at C = 48, where
the per-operator cost dominates, and level at C = 128 and in int8 (docs/experiments/2026-12-16-latency.md). The
ONNX graph (export.py) is this module in eval mode, so training and serving share one
definition; the eval-mode branches below (batch norm as a multiply-add, biases that a
normalisation cancels left out) are exact algebraic rewrites that shorten the exported graph. In
training, batch norm's batch statistics are per cloud (`context_batch_norm`).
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
    """A pointwise convolution written as MatMul so the exported graph is a single GEMM.

    `bias=False` where a normalisation over N follows: it subtracts the mean over N, so a
    per-channel bias would cancel exactly and never receive a gradient.
    """

    def __init__(self, c_in: int, c_out: int, groups: int = 1, bias: bool = True):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(c_out, c_in))
        self.bias = nn.Parameter(torch.zeros(c_out)) if bias else None
        if groups > 1:
            # Grouped convolution as a block-diagonal dense matrix: the mask folds into the
            # weight at export, and these matrices are too small for the zeros to matter.
            mask = torch.block_diag(*[torch.ones(c_out // groups, c_in // groups)] * groups)
            self.register_buffer("mask", mask, persistent=False)
        else:
            self.mask = None
        nn.init.kaiming_uniform_(self.weight, a=5**0.5)
        if self.bias is not None:
            bound = 1 / (c_in / groups) ** 0.5
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.weight if self.mask is None else self.weight * self.mask
        if torch.onnx.is_in_onnx_export():
            # Broadcast MatMul: onnxruntime runs it as a batched GEMM without copies.
            y = torch.matmul(w, x)
            return y if self.bias is None else y + self.bias[:, None]
        # In eager PyTorch the broadcast matmul copies x; (b)bmm over an expanded view does not.
        if self.bias is None:
            return torch.bmm(w.expand(x.shape[0], -1, -1), x)
        return torch.baddbmm(self.bias[None, :, None], w.expand(x.shape[0], -1, -1), x)


def batch_norm_affine(bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Eval-mode batch norm as the per-channel map f -> scale * f + shift."""
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    return scale, bn.bias - bn.running_mean * scale


def batch_norms(net: nn.Module) -> list[nn.BatchNorm1d]:
    return [m for m in net.modules() if isinstance(m, nn.BatchNorm1d)]


def context_norm(f: torch.Tensor) -> torch.Tensor:
    """Per sample, per channel: (f - mean_N) / sqrt(var_N + eps), biased variance.

    Written as LayerNormalization over the last (N) axis: onnxruntime runs it as one kernel
    parallel over rows, where its InstanceNormalization (the same maths) is single-threaded,
    even with batch norm folded into it.
    """
    return F.layer_norm(f, f.shape[-1:], eps=CN_EPS)


def context_batch_norm(f: torch.Tensor, bn: nn.BatchNorm1d, clouds: int = 1) -> torch.Tensor:
    """BN(CN(f)), f holding `clouds` clouds stacked on the batch axis. In training each cloud
    has its own batch statistics, as when the clouds ran through the layer one after the other;
    in eval mode BN is its per-channel multiply-add (no running-statistics op)."""
    if bn.training:
        return torch.cat([bn(part) for part in context_norm(f).chunk(clouds)])
    scale, shift = batch_norm_affine(bn)
    return context_norm(f) * scale[:, None] + shift[:, None]


class CNBlock(nn.Module):
    """f + [conv -> CN -> BN -> ReLU] x 2, the CN-Net / 3DRegNet residual block."""

    def __init__(self, c: int):
        super().__init__()
        self.conv1, self.conv2 = Conv1x1(c, c, bias=False), Conv1x1(c, c, bias=False)
        self.bn1 = nn.BatchNorm1d(c, eps=CN_EPS)
        self.bn2 = nn.BatchNorm1d(c, eps=CN_EPS)

    def forward(self, f: torch.Tensor, clouds: int = 1) -> torch.Tensor:
        h = F.relu(context_batch_norm(self.conv1(f), self.bn1, clouds))
        h = F.relu(context_batch_norm(self.conv2(h), self.bn2, clouds))
        return f + h


def weighted_sum_over_n(f: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """sum_n w[b, 0, n] * f[b, :, n] -> [B, C, 1], as a GEMV (one pass, no [B, C, N] temporary).

    w goes from [B, 1, N] to [B, N, 1] by moving its unit axis (the same memory) rather than by a
    transpose: onnxruntime fuses a Transpose into its MatMul as a transposed GEMM, which ran
    this GEMV about 3x slower (docs/experiments/2026-12-16-latency.md).
    """
    return torch.matmul(f, w.unsqueeze(-1).squeeze(1))


class CFDLayer(nn.Module):
    """One coarse-to-fine drift step: shared CN block, weighted global interaction, drift."""

    def __init__(self, c: int, pooling: str):
        super().__init__()
        self.block = CNBlock(c)
        self.register_buffer("difference", torch.tensor([[-1.0, 1.0]]), persistent=False)
        self.pooling = pooling
        if pooling == "weighted":
            self.weight_conv = Conv1x1(c, 1)
        elif pooling != "mean":
            raise ValueError(f"unknown delta_pooling {pooling!r}")

    def forward(self, f: torch.Tensor):
        """f: [fx; fy] stacked on the batch axis, [2B, C, N] -> (f with fx drifted by delta,
        delta [B, C], the new difference fy - fx)."""
        f = self.block(f, clouds=2)
        # fy - fx as [-1, 1] @ [fx; fy]: one GEMV over the stack (slicing it copies both halves)
        diff = (self.difference @ f.reshape(2, -1)).reshape(-1, *f.shape[1:])
        if self.pooling == "weighted":
            w = torch.sigmoid(self.weight_conv(diff))  # [B, 1, N]
            delta = weighted_sum_over_n(diff, w) / (w.sum(-1, keepdim=True) + 1e-6)  # [B, C, 1]
        else:
            delta = diff.mean(-1, keepdim=True)
        # Only the source drifts: one pass over the stack with a zero shift for the target,
        # rather than splitting and re-stacking it.
        f = f + torch.cat([delta, torch.zeros_like(delta)])
        return f, delta[..., 0], diff - delta


class ChannelAttention(nn.Module):
    """Instance-unique channel attention: u_i * sigmoid(G2(ReLU(G1(u_i)))) per correspondence."""

    def __init__(self, c: int, reduction: int, groups: int):
        super().__init__()
        self.g1 = Conv1x1(c, c // reduction, groups)
        self.g2 = Conv1x1(c // reduction, c, groups)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        return u * torch.sigmoid(self.g2(F.relu(self.g1(u))))


class SCAUnit(nn.Module):
    """h(u) = ChannelAtt(ReLU(BN(WeightedCN(conv(u))))).

    Neither the conv nor the attention logit has a bias: the softmax over N ignores a constant
    logit shift, and the weighted CN subtracts the weighted mean.
    """

    def __init__(self, cfg: ModelConfig):
        c = cfg.channels
        super().__init__()
        self.conv = Conv1x1(c, c, bias=False)
        self.attention_logit = Conv1x1(c, 1, bias=False)
        self.bn = nn.BatchNorm1d(c, eps=CN_EPS)
        self.channel_att = ChannelAttention(c, cfg.attention_reduction, cfg.attention_groups)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        u = self.conv(u)
        a = torch.softmax(self.attention_logit(u), dim=-1)  # [B, 1, N]
        centred = u - weighted_sum_over_n(u, a)
        inv_std = torch.rsqrt(weighted_sum_over_n(centred * centred, a) + CN_EPS)  # [B, C, 1]
        if self.bn.training:
            u = self.bn(centred * inv_std)
        else:  # BN folded into the per-sample scale: one multiply-add pass over [B, C, N]
            scale, shift = batch_norm_affine(self.bn)
            u = centred * (inv_std * scale[:, None]) + shift[:, None]
        return self.channel_att(F.relu(u))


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
        pts = correspondences.transpose(1, 2)  # [B, 6, N]
        x, y = pts[:, :3], pts[:, 3:]
        f = self.embed(torch.cat([x, y]))  # the Siamese layers see both clouds as one batch
        deltas, feature = [], None
        for layer in self.cfd:
            f, delta, diff = layer(f)
            deltas.append(delta)
            # element-wise max over the K layers' differences, kept as a running maximum
            feature = diff if feature is None else torch.maximum(feature, diff)
        translation = self.translation_mlp(torch.cat(deltas, -1))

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
DEFAULT_CENTERING = CENTERINGS[0]  # what training uses unless configured otherwise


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
    # Hard-example weighting inside l_cls: each inlier weighted by (1 - p)^gamma and each outlier
    # by p^gamma (p = sigmoid(logit), not differentiated), each class normalised by its weights.
    # What the consensus uses is the top of the ranking, so the outliers scored highest and the
    # inliers scored lowest are the ones that cost it pairs. 0 is the paper's balanced BCE.
    cls_focal_gamma: float = 0.0


def losses(
    correspondences: torch.Tensor,
    labels: torch.Tensor,
    r_gt: torch.Tensor,
    t_gt: torch.Tensor,
    translation: torch.Tensor,
    logits: torch.Tensor,
    drift: torch.Tensor,
    cls_focal_gamma: float = 0.0,
) -> dict[str, torch.Tensor]:
    """The paper's four losses (docs/design.md#training), each averaged over the batch.

    All inputs are in the network's (centred) frame; labels [B, N] in {0, 1}.
    """
    x, y = correspondences[..., :3], correspondences[..., 3:]
    m = labels.to(x.dtype)
    n = x.shape[1]

    l_trans = (translation - t_gt).norm(dim=-1).mean()

    bce = F.binary_cross_entropy_with_logits(logits, m, reduction="none")
    w_pos, w_neg = m, 1 - m
    if cls_focal_gamma:
        p = torch.sigmoid(logits.detach())
        w_pos, w_neg = w_pos * (1 - p) ** cls_focal_gamma, w_neg * p**cls_focal_gamma
    pos = (bce * w_pos).sum(1) / w_pos.sum(1).clamp(min=1e-12)
    neg = (bce * w_neg).sum(1) / w_neg.sum(1).clamp(min=1e-12)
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


def centre(correspondences: torch.Tensor, centering: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """[B, N, 6] in the caller's frame -> the network's input (x - c_x, y - c_y), c_x, c_y."""
    cx, cy = centring_points(correspondences, centering)
    return correspondences - torch.cat([cx, cy], -1)[:, None], cx, cy


def register(net, correspondences: torch.Tensor, centering: str) -> dict[str, torch.Tensor]:
    """The full pipeline serving runs: centre, network, weighted SVD, un-centre.

    correspondences [B, N, 6] in the caller's frame -> rotation [B, 3, 3], translation [B, 3]
    (y ≈ R x + t), logits [B, N], plus the centred network input and raw network translation.
    With x' = x - c_x and y' = y - c_y the network sees y' ≈ R x' + t', so t = t' + c_y - R c_x.
    """
    centred, cx, cy = centre(correspondences, centering)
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
