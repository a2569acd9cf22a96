"""The reference the RoI-level stereo is measured against: a dense, image-level temporal plane-sweep cost
volume in the style of BEVStereo / STS, on the same stride-s feature maps.

Every feature-map pixel of every view is swept over depth planes covering [d_min, d_max] with the *same
relative depth resolution* as RTSM's D hypotheses in [d/alpha, alpha d] (eq. 13: consecutive hypotheses differ
by the factor alpha^(2/(D-1))), warped into the previous frame of the same camera (ego motion E), bilinearly
sampled, correlated by an inner product and regularised by the same 3D CNN as RTSM (paper variant). It exists
only as a benchmark reference; the model never uses it.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from smv2d.model.rtsm import CostRegularizer3D, warp_to_source


def dense_bins(alpha: float, depths: int, d_min: float = 1.0, d_max: float = 61.0) -> int:
    """Planes needed to cover [d_min, d_max] at RTSM's ratio alpha^(2/(D-1)) between neighbouring depths."""
    ratio = alpha ** (2.0 / (depths - 1))
    return 1 + math.ceil(math.log(d_max / d_min) / math.log(ratio))


def plane_depths(bins: int, d_min: float, d_max: float, device=None) -> torch.Tensor:
    k = torch.arange(bins, device=device, dtype=torch.float32) / (bins - 1)
    return d_min * (d_max / d_min) ** k  # the same spacing-increasing law as eq. 13


class DensePlaneSweep(torch.nn.Module):
    def __init__(self, bins: int, d_min: float = 1.0, d_max: float = 61.0):
        super().__init__()
        self.bins, self.d_min, self.d_max = bins, d_min, d_max
        self.regularizer = CostRegularizer3D()

    def depths(self, device=None) -> torch.Tensor:
        return plane_depths(self.bins, self.d_min, self.d_max, device)

    def forward(
        self,
        current: torch.Tensor,
        previous: torch.Tensor,
        K_feat: torch.Tensor,
        cam_to_ego: torch.Tensor,
        E: torch.Tensor,
    ) -> torch.Tensor:
        """current / previous (N, C, h, w) features of N views; K_feat (N, 4, 4) feature-map intrinsics;
        cam_to_ego (N, 4, 4); E (4, 4) previous ego -> current ego. Returns per-pixel depths (N, h, w)."""
        cost = self.cost_volume(current, previous, K_feat, cam_to_ego, E)
        prob = self.regularizer.net(cost[:, None]).squeeze(1).softmax(dim=1)  # (N, D, h, w)
        return (prob * self.depths(current.device).view(1, -1, 1, 1)).sum(dim=1)

    def cost_volume(
        self,
        current: torch.Tensor,
        previous: torch.Tensor,
        K_feat: torch.Tensor,
        cam_to_ego: torch.Tensor,
        E: torch.Tensor,
    ) -> torch.Tensor:
        """(N, D, h, w) inner products of each current pixel with the previous frame sampled at every plane."""
        N, C, h, w = current.shape
        D = self.bins
        depths = self.depths(current.device)
        v, u = torch.meshgrid(
            torch.arange(h, device=current.device) + 0.5, torch.arange(w, device=current.device) + 0.5, indexing="ij"
        )
        uv = torch.stack([u, v], dim=-1).reshape(1, h * w, 1, 2).expand(N, h * w, D, 2).reshape(N, -1, 2)
        d = depths.view(1, 1, D).expand(N, h * w, D).reshape(N, -1)
        uv_src, d_src = warp_to_source(uv, d, K_feat, cam_to_ego, K_feat, cam_to_ego, E.expand(N, 4, 4))
        grid = torch.stack([uv_src[..., 0] / w, uv_src[..., 1] / h], dim=-1) * 2 - 1
        grid = torch.where((d_src > 1e-3)[..., None], grid, grid.new_full((), 2.0))
        src = F.grid_sample(previous, grid.view(N, h * w, D, 2), align_corners=False)  # (N, C, h*w, D)
        cost = (current.flatten(2)[..., None] * src).sum(dim=1) / C**0.5  # (N, h*w, D)
        return cost.transpose(1, 2).reshape(N, D, h, w)
