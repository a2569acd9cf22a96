"""Ours, beyond the paper (``model.roi_heading_loss_weight``): the heading read from the RoI features themselves.

The decoder's L1 on (sin, cos) learns the axis of an object and not its direction on the synthetic world (mAOE at
chance, modulo pi ~0.4), and a direction classifier on the decoder query (``model.heading_flip``) stays at chance
too. The pixels of a GT box tell front from back (a small CNN on the crops: 0.88, scripts/orientation_pixel_probe.py)
and the image stage keeps part of it (0.66 on the warm start's RoI features). So this head regresses, from each RoI's
7x7 features, the allocentric heading alpha (relative to the ray from the RoI's camera to the object: what its
appearance determines, SMOKE / FCOS3D / MonoFlex), trained on the RoIs that overlap a GT box; its gradient reaches
the image stage where that is trained. At decoding it resolves the decoder heading's front / back: the decoded
heading is turned by pi where it points away from the RoI's (the field's ``dir_cls`` on image features).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from smv2d.model.head import rotate_heading, turn_heading

SYMMETRIC_CLASSES = frozenset({"traffic_cone", "barrier", "construction_cone", "construction_barrel", "bollard"})
"""Classes without a front and a back (nuScenes' devkit scores no cone orientation and barriers modulo pi; AV2's
cones, barrels, bollards): no heading target."""


class RoIHeading(nn.Module):
    """(M, C, r, r) RoI features -> (M, 2) unit (sin alpha, cos alpha), alpha relative to the camera's viewing ray."""

    def __init__(self, channels: int, roi_size: int, hidden_dims: int = 128):
        super().__init__()
        reduced = max(channels // 2, 16)
        self.net = nn.Sequential(
            nn.Conv2d(channels, reduced, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Flatten(),
            nn.Linear(reduced * roi_size * roi_size, hidden_dims),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dims, 2),
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.net(features), dim=-1, eps=1e-6)


def ray_azimuth(centres: torch.Tensor, cam_to_ego: torch.Tensor) -> torch.Tensor:
    """(M, >=2) ego-frame centres, (M, 4, 4) their cameras -> (M,) azimuth of the ray from the camera to the centre."""
    d = centres[:, :2] - cam_to_ego[:, :2, 3]
    return torch.atan2(d[:, 1], d[:, 0])


def heading_loss(
    pred: torch.Tensor, yaws: torch.Tensor, centres: torch.Tensor, cam_to_ego: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """Mean 1 - cos(alpha_hat - alpha) over the RoIs in ``mask``: pred (M, 2) unit (sin, cos); the GT yaws (M,) and
    centres (M, 3) of the RoIs' objects (anything where ``mask`` is false), the RoIs' cameras (M, 4, 4)."""
    if not mask.any():
        return pred.sum() * 0.0
    alpha = yaws[mask] - ray_azimuth(centres[mask], cam_to_ego[mask])
    return (1.0 - (pred[mask] * torch.stack([alpha.sin(), alpha.cos()], dim=-1)).sum(-1)).mean()


def resolve_direction(boxes: torch.Tensor, pred: torch.Tensor, cam_to_ego: torch.Tensor) -> torch.Tensor:
    """Decoded code (M, 10) of the queries built from the M RoIs -> the same with (sin, cos) negated where the decoded
    heading is more than 90 degrees from the RoI's (its alpha turned into the ego frame at the decoded centre)."""
    roi_yaw = rotate_heading(pred, ray_azimuth(boxes[:, :2], cam_to_ego))  # alpha + the ray's azimuth
    return turn_heading(boxes, (boxes[:, 6:8] * roi_yaw).sum(-1) < 0)
