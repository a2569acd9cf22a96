"""Upper bounds (ours): each oracle replaces one link of the pipeline by the ground truth, so that a study can ask
"what would the rest do if this link were right". ``build_model`` swaps them in for the module they replace;
each keeps that module's parameters (unused), so checkpoints and the initialisation order stay the same.

- ``OracleDetector`` (``model.detector = oracle``, in detector2d.py): projected GT 2D boxes as proposals.
- ``OracleMatching`` (``model.oracle_matching``): A_t from the GT track identities instead of MASM.
- ``OraclePriorStereo`` (``model.oracle_prior_noise >= 0``): the eq. 12 prior depth from the GT depth.
- ``OracleMovingHead`` (``model.oracle_moving``): the moving head's call from the GT object's speed.
"""

from __future__ import annotations

import torch

from smv2d.model.masm import MotionAwareSoftMatching
from smv2d.model.memory import FrameMemory
from smv2d.model.moving_head import MovingHead, moving_targets
from smv2d.model.rtsm import RoITemporalStereo, StereoConfig, StereoInputs
from smv2d.model.supervision import NO_IDENTITY, RoITruth, oracle_assignment


class OracleMatching(MotionAwareSoftMatching):
    """A_t uniform over the previous RoIs of the same GT object, else all on the dummy column (eq. 3's alignment
    kept). Nothing to train: the matching loss is not computed."""

    trainable = False

    def forward(
        self,
        embeddings: torch.Tensor,
        memory: FrameMemory,
        E: torch.Tensor,
        dt: float,
        positions: torch.Tensor | None = None,
        truth: RoITruth | None = None,
    ) -> dict[str, torch.Tensor]:
        previous = (
            memory.identities
            if memory.identities is not None
            else torch.full((len(memory),), NO_IDENTITY, dtype=torch.long, device=embeddings.device)
        )
        current = (
            truth.identity
            if truth is not None
            else torch.full((len(embeddings),), NO_IDENTITY, dtype=torch.long, device=embeddings.device)
        )
        return {"A": oracle_assignment(current, previous), "aligned": self.align(memory, E, dt)}


class OraclePriorStereo(RoITemporalStereo):
    """The eq. 12 prior depth replaced by the GT centre's depth x (1 + N(0, ``noise``)) where the RoI has a GT
    object (and a history with real mass)."""

    def __init__(self, roi_size: int, config: StereoConfig, noise: float):
        super().__init__(roi_size, config)
        self.noise = noise

    def forward(self, x: StereoInputs, truth: RoITruth | None = None, prior_depth=None) -> dict[str, torch.Tensor]:
        depth = (
            truth.depth
            if truth is not None and truth.depth is not None
            else torch.full((len(x.A),), float("nan"), device=x.A.device)
        )
        return super().forward(x, prior_depth=depth * (1 + self.noise * torch.randn_like(depth)))


class OracleMovingHead(MovingHead):
    """The head's logit replaced by +-10 from the GT object's speed where the RoI has a GT object of known
    velocity; nothing to train."""

    trainable = False

    def forward(
        self,
        embedding,
        position,
        displacement,
        matched,
        roi_features=None,
        evidence=None,
        truth: RoITruth | None = None,
    ) -> torch.Tensor:
        logits = super().forward(embedding, position, displacement, matched, roi_features, evidence)
        if truth is None or truth.velocities is None:
            return logits
        target, known = moving_targets(truth.velocities.to(logits), truth.gt_index)
        return torch.where(known, 20.0 * target - 10.0, logits.detach())
