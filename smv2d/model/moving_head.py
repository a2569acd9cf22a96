"""Ours, beyond the paper (``model.moving_head_loss_weight``): which RoIs show a moving object.

Eq. 14 warps with the ego motion alone, so the sweep of RTSM reads the depth of a static world: an object moving
along the temporal baseline fakes a depth, and the S-config's velocity head, trained with an L1 loss where most
objects stand still, is drawn to predict 0 for every object (docs/experiments/two-view-bound.md, motion.md).
Detectors of the field classify motion instead of regressing it (nuScenes' ``vehicle.moving`` / ``vehicle.parked``
attributes, FCOS3D / PGD's attribute branch): this head does so per RoI, from the mono query's embedding (what the
object is), its mono position (where it is: a driving lane, a kerb) and its displacement from the matched previous
centre over dt (what a tracker sees), all detached, so that it reads the 3D stage without moving it (with
``model.moving_head_roi_features`` also the RoI's features, whose gradient reaches the image stage, as the RoI
heading's does). Trained with a binary cross-entropy on "the RoI's GT object is faster than ``MOVING_SPEED``". The
gate reads its probability, and with ``model.stereo_static_only`` RTSM gives the RoIs it calls moving no stereo
history (eq. 20's mono fallback).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

SWEEP_EVIDENCE = 7
"""Inputs of ``model.moving_head_sweep``: RTSM's ``motion_evidence`` (5) and the sin / cos of the RoI's ray azimuth."""

MOVING_SPEED = 0.5
"""m/s: a GT object faster than this counts as moving (the diagnostics' rule; nuScenes' attribute rule is similar)."""


class MovingHead(nn.Module):
    """(M, D) embeddings, (M, 3) ego-frame positions (m), (M, 2) displacement velocities (m/s), (M,) bool matched ->
    (M,) logits of "the RoI's object moves"."""

    def __init__(
        self, embed_dims: int, hidden_dims: int = 64, roi_channels: int = 0, roi_size: int = 7, sweep: bool = False
    ):
        super().__init__()
        self.sweep = sweep  # ours (model.moving_head_sweep): what the static-world sweep says, see forward's evidence
        inputs = embed_dims + 6 + (SWEEP_EVIDENCE if sweep else 0)
        self.net = nn.Sequential(
            nn.Linear(inputs, hidden_dims),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dims, hidden_dims),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dims, 1),
        )
        # ``model.moving_head_roi_features``: a branch on the RoI's own features, trained into the image stage (which
        # way the object faces against its lane: an oncoming car in a lane, a parked one at the kerb)
        self.roi_branch = (
            nn.Sequential(
                nn.Conv2d(roi_channels, max(roi_channels // 2, 16), 3, padding=1),
                nn.ReLU(inplace=True),
                nn.Flatten(),
                nn.Linear(max(roi_channels // 2, 16) * roi_size * roi_size, hidden_dims),
            )
            if roi_channels
            else None
        )

    trainable = True
    """Whether its loss trains it (``OracleMovingHead``: no)."""

    def forward(
        self,
        embedding: torch.Tensor,
        position: torch.Tensor,
        displacement: torch.Tensor,
        matched: torch.Tensor,
        roi_features: torch.Tensor | None = None,
        evidence: torch.Tensor | None = None,
        truth=None,
    ) -> torch.Tensor:
        """``evidence`` (with ``sweep``): (M, SWEEP_EVIDENCE) RTSM's ``motion_evidence`` and sin / cos of the ray
        azimuth; None (no memory) reads as zeros, and unmatched RoIs' evidence is zeroed as their displacement.
        ``truth`` is read by the oracle only (``OracleMovingHead``)."""
        m = matched.to(embedding)[:, None]
        # in units of about a lane (10 m): a driving lane (|y| ~ 3.5 m) against a kerb (6-7.5 m) is a difference the
        # first layer sees at its initial scale, which a position normalised to the 100 m range would hide
        where = torch.cat([position[:, :2], position[:, 1:2].abs()], dim=1) / 10.0
        cue = torch.cat([where.clamp(-6.0, 6.0), (displacement / 10.0).clamp(-3.0, 3.0) * m, m], dim=1)
        if self.sweep:
            if evidence is None:
                evidence = cue.new_zeros(len(cue), SWEEP_EVIDENCE)
            cue = torch.cat([cue, evidence.clamp(-3.0, 3.0) * m], dim=1)
        x = torch.cat([embedding, cue], dim=1).detach()
        if self.roi_branch is None:
            return self.net(x).squeeze(1)
        hidden = self.net[0](x) + self.roi_branch(roi_features)
        return self.net[1:](hidden).squeeze(1)


def moving_targets(velocities: torch.Tensor, gt_index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(G, >=2) GT velocities (NaN: unknown) and (M,) GT index per RoI (-1: none) -> (M,) float targets and the
    (M,) bool mask of RoIs that have one."""
    if len(velocities) == 0:
        return gt_index.new_zeros(gt_index.shape, dtype=torch.float32), gt_index < -1
    v = velocities[gt_index.clamp(min=0), :2]
    known = (gt_index >= 0) & torch.isfinite(v).all(dim=1)
    return (torch.nan_to_num(v).norm(dim=1) > MOVING_SPEED).float(), known


def moving_loss(logits: torch.Tensor, velocities: torch.Tensor, gt_index: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of the head on the RoIs with a GT object of known velocity (0 without any)."""
    target, known = moving_targets(velocities.to(logits), gt_index)
    if not known.any():
        return logits.sum() * 0.0
    return F.binary_cross_entropy_with_logits(logits[known], target[known])
