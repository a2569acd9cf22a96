"""RoIAlign per view on [features || 3D position embedding] (eq. 1) and the equivalent intrinsics of
each RoI (eq. 10-11).

RoI pixel convention: RoIAlign with ``aligned=True`` samples bin (i, j) of a box at image position
(x_min + (j + 0.5) w / W_roi, y_min + (i + 0.5) h / H_roi), i.e. at RoI coordinates (j + 0.5, i + 0.5)
under the equivalent intrinsics below; so no half-pixel correction is needed (the released code's
0.5 / scale shift belongs to a different pixel convention).

The position embedding (PETR style: camera-ray points at LID-spaced depth bins, normalised to the
point-cloud range, through a 1x1-conv MLP) is evaluated directly at each RoI's 7x7 sample points
instead of on the whole map and then RoI-aligned: it is a pointwise function of the ray, so the two
agree up to bilinear interpolation, and this costs M x 49 rays instead of the full feature map.
"""

from __future__ import annotations

import torch
from torch import nn
from torchvision.ops import roi_align

from smv2d.model.geometry import apply_transform, pad_intrinsics


def equivalent_intrinsics(K: torch.Tensor, boxes: torch.Tensor, roi_size: int) -> torch.Tensor:
    """Eq. 11: (M, 3, 3) camera intrinsics and (M, 4) boxes -> (M, 4, 4) RoI intrinsics."""
    Keq = pad_intrinsics(K).clone()
    w = (boxes[:, 2] - boxes[:, 0]).clamp(min=1e-3)
    h = (boxes[:, 3] - boxes[:, 1]).clamp(min=1e-3)
    rx, ry = roi_size / w, roi_size / h
    Keq[:, 0, 0] = K[:, 0, 0] * rx
    Keq[:, 1, 1] = K[:, 1, 1] * ry
    Keq[:, 0, 2] = (K[:, 0, 2] - boxes[:, 0]) * rx
    Keq[:, 1, 2] = (K[:, 1, 2] - boxes[:, 1]) * ry
    Keq[:, 0, 1] = K[:, 0, 1] * rx
    return Keq


def roi_grid(roi_size: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(roi_size^2, 2) RoI-frame pixel centres (u, v), row-major like RoIAlign's output."""
    c = torch.arange(roi_size, device=device, dtype=dtype) + 0.5
    v, u = torch.meshgrid(c, c, indexing="ij")
    return torch.stack([u.flatten(), v.flatten()], dim=-1)


def lid_depths(num_bins: int, depth_range: tuple[float, float], device=None) -> torch.Tensor:
    """Linear-increasing discretisation (PETR / MV2D): bin widths grow linearly with the index."""
    lo, hi = depth_range
    index = torch.arange(num_bins, device=device, dtype=torch.float32)
    bin_size = (hi - lo) / (num_bins * (1 + num_bins))
    return lo + bin_size * index * (index + 1)


class RoIPositionEmbedding(nn.Module):
    """3D position embedding of every RoI sample point (PETR style)."""

    def __init__(
        self,
        embed_dims: int,
        depth_bins: int,
        depth_range: tuple[float, float],
        point_cloud_range: tuple[float, ...],
        roi_size: int,
    ):
        super().__init__()
        self.roi_size = roi_size
        self.register_buffer("depths", lid_depths(depth_bins, depth_range), persistent=False)
        self.register_buffer("pc_min", torch.tensor(point_cloud_range[:3], dtype=torch.float32), persistent=False)
        self.register_buffer(
            "pc_size", torch.tensor(point_cloud_range[3:], dtype=torch.float32) - self.pc_min, persistent=False
        )
        self.encoder = nn.Sequential(
            nn.Linear(3 * depth_bins, 4 * embed_dims), nn.ReLU(inplace=True), nn.Linear(4 * embed_dims, embed_dims)
        )

    def forward(self, Keq: torch.Tensor, cam_to_ego: torch.Tensor) -> torch.Tensor:
        """(M, 4, 4) RoI intrinsics and camera->ego -> (M, C, roi, roi)."""
        M = Keq.shape[0]
        uv = roi_grid(self.roi_size, Keq.device)  # (P, 2)
        d = self.depths  # (D,)
        pix = torch.cat([uv[:, None, :] * d[None, :, None], d[None, :, None].expand(len(uv), -1, 1)], dim=-1)
        pix = pix.reshape(1, -1, 3).expand(M, -1, -1)  # (M, P*D, 3)  = (u d, v d, d)
        K_inv = torch.linalg.inv(Keq[:, :3, :3])
        cam = pix @ K_inv.transpose(-1, -2)
        ego = apply_transform(cam_to_ego, cam)  # (M, P*D, 3)
        norm = ((ego - self.pc_min) / self.pc_size).clamp(1e-5, 1 - 1e-5)
        logits = torch.log(norm / (1 - norm))  # inverse sigmoid, as PETR
        x = logits.reshape(M, len(uv), 3 * len(d))  # (M, P, D*3); explicit sizes: M may be 0 (no proposals)
        emb = self.encoder(x)  # (M, P, C)
        return emb.transpose(1, 2).reshape(M, emb.shape[-1], self.roi_size, self.roi_size)


class RoIFeatures(nn.Module):
    """Eq. 1: RoIAlign of the stride-s feature map per view, plus each RoI's equivalent intrinsics and PE."""

    def __init__(self, roi_size: int, stride: int, position_embedding: RoIPositionEmbedding):
        super().__init__()
        self.roi_size, self.stride = roi_size, stride
        self.position_embedding = position_embedding

    def forward(
        self,
        features: torch.Tensor,
        boxes: torch.Tensor,
        views: torch.Tensor,
        K: torch.Tensor,
        cam_to_ego: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """features (N, C, h, w); boxes (M, 4) input pixels; views (M,) camera index; K (N, 3, 3); cam_to_ego (N, 4, 4)."""
        rois = torch.cat([views[:, None].to(boxes.dtype), boxes], dim=1)
        feats = roi_align(
            features, rois, output_size=self.roi_size, spatial_scale=1.0 / self.stride, sampling_ratio=2, aligned=True
        )  # (M, C, 7, 7)
        Keq = equivalent_intrinsics(K[views], boxes, self.roi_size)  # eq. 11
        c2e = cam_to_ego[views]
        pe = self.position_embedding(Keq, c2e)
        return {"features": feats, "pos": pe, "Keq": Keq, "cam_to_ego": c2e, "boxes": boxes, "views": views}
