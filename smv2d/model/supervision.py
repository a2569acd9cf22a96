"""Ours, beyond the paper: GT track identities of the RoIs, and what they give the temporal branch.

Every RoI whose 2D box overlaps a GT 2D box of its view (IoU >= 0.5, the best one) takes that box's GT
index and track identity (nuScenes instance token / AV2 track uuid, hashed to an int64); others get -1.
From the identities of the current and the previous RoIs come the matching targets (the previous RoIs
of the same object, or the dummy column for a new object), SuperGlue's negative log-likelihood on A_t,
the oracle assignment (an upper bound) and the diagnostics of ``smv2d eval``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torchvision.ops import box_iou

from smv2d.data.loader import NO_IDENTITY, identity_hash  # noqa: F401  (re-exported: the model's identities)


def roi_identities(
    boxes: torch.Tensor,
    views: torch.Tensor,
    gt_boxes2d: list[torch.Tensor],
    gt_index2d: list[torch.Tensor],
    instances: torch.Tensor,
    iou_thr: float = 0.5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """boxes (M, 4), views (M,); per view the GT 2D boxes (K_v, 4) and their GT indices (K_v,);
    instances (G,) identity per GT box -> (gt index (M,), identity (M,)), -1 where no GT box overlaps."""
    M = boxes.shape[0]
    gt_index = torch.full((M,), NO_IDENTITY, dtype=torch.long, device=boxes.device)
    for v, (gb, gi) in enumerate(zip(gt_boxes2d, gt_index2d)):
        sel = (views == v).nonzero(as_tuple=True)[0]
        if len(sel) == 0 or len(gb) == 0:
            continue
        best, arg = box_iou(boxes[sel], gb.to(boxes)).max(dim=1)
        ok = best >= iou_thr
        gt_index[sel[ok]] = gi.to(boxes.device)[arg[ok]].long()
    identity = (
        torch.where(
            gt_index >= 0, instances.to(boxes.device)[gt_index.clamp(min=0)], torch.full_like(gt_index, NO_IDENTITY)
        )
        if len(instances)
        else gt_index.clone()
    )
    return gt_index, identity


def matching_targets(current: torch.Tensor, previous: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(M,) and (M',) identities -> targets (M, M'+1) bool (same object, or the dummy for a new one) and
    the rows that have a target (M,) (RoIs with an identity)."""
    known = current >= 0
    same = (current[:, None] == previous[None, :]) & known[:, None]
    new = known & ~same.any(dim=1)
    return torch.cat([same, new[:, None]], dim=1), known


def matching_nll(A: torch.Tensor, targets: torch.Tensor, rows: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """SuperGlue's loss on the assignment: -log of the mass A_t puts on each row's target columns."""
    if not rows.any():
        return A.sum() * 0.0
    mass = (A * targets).sum(dim=1)[rows]
    return -(mass + eps).log().mean()


def oracle_assignment(current: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
    """A_t from identities: uniform over the previous RoIs of the same object, else all on the dummy."""
    targets, known = matching_targets(current, previous)
    targets = targets.clone()
    targets[~known, -1] = True  # no identity (a false positive): no history
    A = targets.float()
    return A / A.sum(dim=1, keepdim=True)


@dataclass
class RoITruth:
    """What the ground truth says about a sample's M RoIs (ours: supervision, oracles, diagnostics)."""

    gt_index: torch.Tensor
    """(M,) long: the GT object of each RoI (-1: none)."""
    identity: torch.Tensor
    """(M,) long: its track identity (-1: none)."""
    depth: torch.Tensor | None = None
    """(M,) its centre's camera depth in the RoI's view (NaN: none)."""
    velocities: torch.Tensor | None = None
    """(G, >=2) the sample's GT velocities (NaN: unknown), indexed by ``gt_index``."""
