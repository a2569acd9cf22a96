"""Dynamic confidence gating (Sec. III-C, eq. 16-20) and the Table V alternatives.

``statistic`` (the paper): the 5-d descriptor of the association row and the appearance consistency,
a two-layer MLP and a sigmoid, forced to 0 (the monocular prior) when the row has no real mass.
``avg``: a fixed 0.5. ``attn``: a single-head attention of the current RoI embedding over its top-K
matched previous embeddings (biased by log A), whose output predicts the confidence. The
rho_real <= eps fallback to mono applies to all three: without history there is no stereo prior.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def association_statistics(A: torch.Tensor, eps: float) -> dict[str, torch.Tensor]:
    """Eq. 17-18 and the peak / gap statistics of each row of A_t (M, M'+1)."""
    real = A[:, :-1]
    rho_real = real.sum(dim=1)  # eq. 17
    rho_dum = A[:, -1]
    if real.shape[1] >= 2:
        top = real.topk(2, dim=1).values
        rho_max, gap = top[:, 0], top[:, 0] - top[:, 1]
    elif real.shape[1] == 1:
        rho_max = gap = real[:, 0]
    else:
        rho_max = gap = torch.zeros_like(rho_dum)
    entropy = -(real * torch.log(real + eps)).sum(dim=1)  # eq. 18
    return {"rho_real": rho_real, "rho_dum": rho_dum, "rho_max": rho_max, "gap": gap, "entropy": entropy}


SWEEP_STATISTICS = 4  # RTSM's peak probability, normalised entropy, window log-width, stereo / mono disagreement


class ConfidenceGate(nn.Module):
    def __init__(
        self,
        channels: int,
        embed_dims: int,
        fusion: str = "statistic",
        hidden: int = 32,
        top_k: int = 4,
        eps: float = 1e-6,
        clamp: bool = False,
        detach: bool = False,
        sweep_statistics: bool = False,
        motion: bool = False,
        moving: bool = False,
    ):
        super().__init__()
        self.fusion, self.eps, self.clamp, self.detach, self.top_k = fusion, eps, clamp, detach, top_k
        self.sweep_statistics = sweep_statistics and fusion == "statistic"
        self.motion = motion and fusion == "statistic"
        self.moving = moving and fusion == "statistic"
        if fusion == "statistic":
            # psi: global average pooling, a linear projection and layer normalisation (eq. 19)
            self.psi = nn.Sequential(
                nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(channels, embed_dims), nn.LayerNorm(embed_dims)
            )
            inputs = 5 + (SWEEP_STATISTICS if self.sweep_statistics else 0) + int(self.motion) + int(self.moving)
            self.mlp = nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 1))  # f_theta
        elif fusion == "attn":
            self.q = nn.Linear(embed_dims, embed_dims)
            self.k = nn.Linear(embed_dims, embed_dims)
            self.v = nn.Linear(embed_dims, embed_dims)
            self.mlp = nn.Sequential(nn.Linear(2 * embed_dims, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 1))

    def forward(
        self,
        A: torch.Tensor,
        roi_features: torch.Tensor,
        previous_features: torch.Tensor,
        embeddings: torch.Tensor,
        previous_embeddings: torch.Tensor,
        history: torch.Tensor | None = None,
        sweep: torch.Tensor | None = None,
        previous_velocities: torch.Tensor | None = None,
        moving_prob: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Returns the confidence c (M,) of the stereo prior and the statistics behind it. ``history`` (M,)
        bool: the RoIs with a usable history (RTSM's mask); default eq. 20's rho_real > eps. ``sweep`` (M, 4):
        RTSM's sweep statistics, read when built with ``sweep_statistics`` (ours); ``previous_velocities`` (M', 2)
        the previous objects' predicted velocities, read when built with ``motion`` (ours); ``moving_prob`` (M,) the
        moving head's probability that the RoI's object moves, read when built with ``moving`` (ours)."""
        stats = association_statistics(A.detach() if self.detach else A, self.eps)
        has_history = stats["rho_real"] > self.eps if history is None else history
        if self.fusion == "avg":
            c = torch.full_like(stats["rho_real"], 0.5)
        elif self.fusion == "attn":
            c = self._attention(A, embeddings, previous_embeddings)
        else:
            n_star = A[:, :-1].argmax(dim=1) if A.shape[1] > 1 else torch.zeros_like(has_history, dtype=torch.long)
            if previous_features.shape[0]:
                phi = F.cosine_similarity(self.psi(roi_features), self.psi(previous_features)[n_star], dim=1)  # eq. 19
            else:
                phi = torch.zeros_like(stats["rho_real"])
            z = torch.stack([1 - stats["rho_dum"], stats["rho_max"], stats["gap"], -stats["entropy"], phi], dim=1)
            if self.sweep_statistics:  # ours: whether the sweep found a depth, not only whether the match holds
                z = torch.cat(
                    [z, sweep.detach() if sweep is not None else z.new_zeros(len(z), SWEEP_STATISTICS)], dim=1
                )
            if self.motion:  # ours: the matched object's speed (a moving object's stereo depth is ambiguous)
                speed = (
                    previous_velocities.detach()[n_star].norm(dim=1)
                    if previous_velocities is not None and len(previous_velocities)
                    else z.new_zeros(len(z))
                )
                z = torch.cat([z, speed.log1p()[:, None]], dim=1)
            if self.moving:  # ours: whether the RoI's object moves, classified (model.moving_head_loss_weight)
                p = moving_prob.detach() if moving_prob is not None else z.new_zeros(len(z))
                z = torch.cat([z, p[:, None]], dim=1)
            if self.detach:
                z = z.detach()
            stats["phi"] = phi
            c = torch.sigmoid(self.mlp(z)).squeeze(1)  # eq. 20, first case
            if self.clamp:
                c = c.clamp(1e-3, 1 - 1e-3)
        c = torch.where(has_history, c, torch.zeros_like(c))  # eq. 20, second case
        return {"confidence": c, **stats}

    def _attention(self, A: torch.Tensor, embeddings: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
        real = A[:, :-1]
        k = min(self.top_k, real.shape[1])
        if k == 0:
            return torch.zeros(A.shape[0], device=A.device)
        weight, idx = real.topk(k, dim=1)
        keys, values = self.k(previous)[idx], self.v(previous)[idx]  # (M, k, C)
        q = self.q(embeddings)[:, None]  # (M, 1, C)
        logits = (q * keys).sum(-1) / math.sqrt(q.shape[-1]) + torch.log(weight + self.eps)
        pooled = (logits.softmax(dim=1)[..., None] * values).sum(dim=1)
        return torch.sigmoid(self.mlp(torch.cat([embeddings, pooled], dim=1))).squeeze(1)


def fuse(p_stereo: torch.Tensor, p_mono: torch.Tensor, confidence: torch.Tensor) -> torch.Tensor:
    """Eq. 16."""
    c = confidence[:, None]
    return c * p_stereo + (1 - c) * p_mono
