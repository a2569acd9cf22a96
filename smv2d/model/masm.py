"""Motion-Aware Soft Matching (MASM, Sec. III-B, yellow block of Fig. 2): eq. 2-8 -> A_t.

Table VI variants (``matching``): ``appearance`` (no motion cue: LN(O_{t-1}) only), ``motion2d``
(the previous RoI's image box as pseudo-motion), ``motion3d`` (the paper: ego-aligned reference
points and motion-aware layer norm from velocity, dt and ego motion).

Sinkhorn (eq. 8): the paper appends a dummy column for new objects. To make the problem balanced,
as SuperGlue does, we also append a dummy row (a learnable score) that absorbs previous objects
with no current match; the returned A_t has only the real rows: each sums to 1 and each real column
to at most 1. ``sinkhorn_mode = "released"`` is the released code's softmax-with-temperature variant.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from smv2d.model.geometry import apply_transform, sine_encoding
from smv2d.model.memory import FrameMemory


class MotionLayerNorm(nn.Module):
    """StreamPETR's motion-aware layer norm (eq. 4-5): gamma(c) * LN(x) + beta(c), starting as plain LN."""

    def __init__(self, dims: int, code_dims: int):
        super().__init__()
        self.norm = nn.LayerNorm(dims, elementwise_affine=False)
        self.hidden = nn.Sequential(nn.Linear(code_dims, dims), nn.ReLU(inplace=True))
        self.gamma = nn.Linear(dims, dims)  # eq. 4, Linear_1
        self.beta = nn.Linear(dims, dims)  # eq. 4, Linear_2
        for layer, bias in ((self.gamma, 1.0), (self.beta, 0.0)):
            nn.init.zeros_(layer.weight)
            nn.init.constant_(layer.bias, bias)

    def forward(self, x: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        h = self.hidden(code)
        return self.gamma(h) * self.norm(x) + self.beta(h)  # eq. 5


def log_sinkhorn(scores: torch.Tensor, dustbin: torch.Tensor, iters: int) -> torch.Tensor:
    """Entropic Sinkhorn in log space with a dummy column (new objects) and a dummy row (lost objects).

    scores (M, M'+1): similarities to the M' previous objects and the dummy column. Returns A (M, M'+1)."""
    M, cols = scores.shape
    Mp = cols - 1
    Z = torch.cat([scores, torch.cat([dustbin.expand(1, Mp), dustbin.view(1, 1)], dim=1)], dim=0)
    norm = -math.log(M + Mp)
    log_mu = torch.cat([scores.new_full((M,), norm), scores.new_full((1,), math.log(max(Mp, 1)) + norm)])
    log_nu = torch.cat([scores.new_full((Mp,), norm), scores.new_full((1,), math.log(max(M, 1)) + norm)])
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(Z + v[None, :], dim=1)
        v = log_nu - torch.logsumexp(Z + u[:, None], dim=0)
    log_P = Z + u[:, None] + v[None, :] - norm
    A = log_P[:M].exp()
    return A / A.sum(dim=1, keepdim=True)  # exact row sums; real columns are <= 1 at convergence


def released_sinkhorn(scores: torch.Tensor, temperature: float, iters: int = 5, mix: float = 0.05) -> torch.Tensor:
    """The released code: softmax with temperature, a few row/column normalisations over the real
    columns (capped at 1), a dummy column and no dummy row, then a 5 % uniform mix."""
    A = torch.softmax(scores / temperature, dim=1)
    Mp = scores.shape[1] - 1
    for _ in range(iters):
        real = A[:, :Mp] / A[:, :Mp].sum(dim=0, keepdim=True).clamp(min=1.0)
        A = torch.cat([real, A[:, Mp:]], dim=1)
        A = A / A.sum(dim=1, keepdim=True)
    return (1 - mix) * A + mix / A.shape[1]


class MotionAwareSoftMatching(nn.Module):
    def __init__(
        self,
        channels: int,
        embed_dims: int,
        matching: str = "motion3d",
        sinkhorn_iters: int = 20,
        sinkhorn_mode: str = "entropic",
        motion_compensation: bool = False,
        point_cloud_range: tuple[float, ...] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0),
        current_position: bool = False,
        distance_cost: bool = False,
    ):
        super().__init__()
        self.matching, self.sinkhorn_iters, self.sinkhorn_mode = matching, sinkhorn_iters, sinkhorn_mode
        self.motion_compensation = motion_compensation
        self.current_position = current_position and matching == "motion3d"
        self.distance_cost = distance_cost
        if distance_cost:  # ours: a learnt weight per metre of BEV distance, softplus(-0.43) = 0.5 at the start
            self.distance_weight = nn.Parameter(torch.tensor(-0.43))
        self.register_buffer("pc_min", torch.tensor(point_cloud_range[:3]), persistent=False)
        self.register_buffer(
            "pc_size", torch.tensor(point_cloud_range[3:]) - torch.tensor(point_cloud_range[:3]), persistent=False
        )
        # O_j: a lightweight conv + average-pool appearance embedding
        self.appearance = nn.Sequential(
            nn.Conv2d(channels, embed_dims, 3, padding=1), nn.ReLU(inplace=True), nn.AdaptiveAvgPool2d(1), nn.Flatten()
        )
        if matching == "motion3d":
            code_dims = 2 * 6 * (2 + 1 + 12)  # PE[v, dt, E_{t-1}^t (3x4)] = 180 dims
            pos_dims = 3
        elif matching == "motion2d":
            code_dims = 2 * 6 * (4 + 1)  # PE[normalised previous box, dt]
            pos_dims = 4
        else:
            code_dims = pos_dims = 0
        if code_dims:
            self.pos_mlp = nn.Sequential(
                nn.Linear(pos_dims, embed_dims), nn.ReLU(inplace=True), nn.Linear(embed_dims, embed_dims)
            )
            self.mln = MotionLayerNorm(embed_dims, code_dims)
        else:
            self.norm = nn.LayerNorm(embed_dims)
        self.proj_history = nn.Linear(embed_dims, embed_dims)  # -> Q'_t
        self.proj_current = nn.Linear(embed_dims, embed_dims)  # -> O'_t
        self.dustbin = nn.Parameter(torch.tensor(0.0))
        self.register_buffer("temperature", torch.tensor(0.25), persistent=False)

    def set_progress(self, fraction: float) -> None:
        """Released Sinkhorn: the temperature anneals from 0.9 to 0.25 over training."""
        self.temperature.fill_(0.9 + (0.25 - 0.9) * min(max(fraction, 0.0), 1.0))

    def embed(self, roi_features: torch.Tensor) -> torch.Tensor:
        return self.appearance(roi_features)

    def align(self, memory: FrameMemory, E: torch.Tensor, dt: float) -> torch.Tensor:
        """Eq. 3: the previous centres in the current ego frame (M', 3). The paper assumes a static world;
        ``motion_compensation`` (ours) first moves each centre by its velocity x dt (``model.motion_velocity``)."""
        centres = memory.centers
        if self.motion_compensation:
            centres = centres + memory.motion_shift(dt)
        return apply_transform(E, centres)

    def history(self, memory: FrameMemory, E: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. 3-6: aligned points Q^p_t (M', 3) and the temporally aligned embeddings Q_t (M', C)."""
        aligned = self.align(memory, E, dt)  # eq. 3
        n = len(memory)
        if self.matching == "motion3d":
            dt_col = memory.centers.new_full((n, 1), dt)
            code = sine_encoding(torch.cat([memory.velocities, dt_col, E[:3, :4].reshape(1, 12).expand(n, 12)], 1))
            pos = (aligned - self.pc_min) / self.pc_size
            q_pe = self.mln(self.pos_mlp(pos), code)  # eq. 5 (first line)
            o_hat = self.mln(memory.embeddings, code)  # eq. 5 (second line)
            return aligned, q_pe + o_hat  # eq. 6
        if self.matching == "motion2d":
            W, H = memory.image_size
            b = memory.boxes
            box = torch.stack(
                [
                    (b[:, 0] + b[:, 2]) / (2 * W),
                    (b[:, 1] + b[:, 3]) / (2 * H),
                    (b[:, 2] - b[:, 0]) / W,
                    (b[:, 3] - b[:, 1]) / H,
                ],
                dim=1,
            )
            code = sine_encoding(torch.cat([box, box.new_full((n, 1), dt)], 1))
            return aligned, self.mln(self.pos_mlp(box), code) + self.mln(memory.embeddings, code)
        return aligned, self.norm(memory.embeddings)

    trainable = True
    """Whether the matching loss trains it (``OracleMatching``: no)."""

    def forward(
        self,
        embeddings: torch.Tensor,
        memory: FrameMemory,
        E: torch.Tensor,
        dt: float,
        positions: torch.Tensor | None = None,
        truth=None,
    ) -> dict[str, torch.Tensor]:
        """embeddings O_t (M, C) of the current RoIs -> A_t (M, M'+1), aligned history points (M', 3).
        A_t keeps its gradient; the model detaches it for the rest of the network (``detach_matching``).
        ``truth`` is read by the oracle only (``OracleMatching``)."""
        aligned, q_hat = self.history(memory, E, dt)
        q_hat = torch.cat([q_hat, q_hat.new_zeros(1, q_hat.shape[1])], dim=0)  # the all-zero dummy
        q_proj = self.proj_history(q_hat)
        if self.current_position and positions is not None:  # ours: where the current object is (mono prior)
            embeddings = embeddings + self.pos_mlp((positions.detach() - self.pc_min) / self.pc_size)
        o_proj = self.proj_current(embeddings)
        S = o_proj @ q_proj.T / math.sqrt(q_proj.shape[1])  # eq. 7
        if self.distance_cost and positions is not None and len(aligned):
            # ours: a tracker's centre-distance association cost (CenterPoint), mono prior to aligned centre
            distance = torch.cdist(positions.detach()[:, :2], aligned[:, :2])
            S = torch.cat([S[:, :-1] - F.softplus(self.distance_weight) * distance, S[:, -1:]], dim=1)
        if self.sinkhorn_mode == "released":
            A = released_sinkhorn(S, float(self.temperature))
        else:
            A = log_sinkhorn(S, self.dustbin, self.sinkhorn_iters)  # eq. 8
        return {"A": A, "aligned": aligned, "similarity": S}
