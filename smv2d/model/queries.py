"""Query generators (Table IV): where the decoder's queries and their reference points come from.

``model.query`` is read here only: ``query_strategy`` says what a strategy needs, ``build_query_generator``
makes its module, and the model calls that module once per sample.

- ``fixed``: learnable reference points and content, PETR style, attending to every RoI's pooled token.
- ``mono``: one query per RoI at the mono prior p_mono (MV2D).
- ``stereo``: at p_stereo where the RoI has a stereo history, else p_mono (no gating).
- ``mixed``: the gated fusion of both (eq. 16), the paper's StereoMV2D.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn

from smv2d.errors import ConfigError
from smv2d.model.decoder import KeySet
from smv2d.model.gating import fuse
from smv2d.model.head import BoxCoder


@dataclass(frozen=True)
class QueryStrategy:
    """What a query strategy needs from the rest of the model."""

    per_roi: bool
    """One query per RoI (its reference point and content come from the RoI); false: learnt fixed queries."""
    reads_history: bool
    """The reference point reads the temporal-stereo branch (MASM, RTSM, gate), hence the previous frame."""


QUERY_STRATEGIES = {
    "fixed": QueryStrategy(per_roi=False, reads_history=False),
    "mono": QueryStrategy(per_roi=True, reads_history=False),
    "stereo": QueryStrategy(per_roi=True, reads_history=True),
    "mixed": QueryStrategy(per_roi=True, reads_history=True),
}


def query_strategy(name: str) -> QueryStrategy:
    try:
        return QUERY_STRATEGIES[name]
    except KeyError:
        raise ConfigError(f"model.query {name!r} is unknown; valid: {', '.join(QUERY_STRATEGIES)}") from None


@dataclass
class Queries:
    """The decoder's input for one sample."""

    content: torch.Tensor
    """(Q, C) query content."""
    reference: torch.Tensor
    """(Q, 3) reference points normalised to the point-cloud range."""
    keys: KeySet | torch.Tensor
    """The cross-attention keys: a ``KeySet`` (per-RoI queries) or (1, T, C) tokens every query reads."""
    key_pos: torch.Tensor | None = None
    """(1, T, C) the tokens' position embeddings (fixed queries; a KeySet carries its own)."""
    p_ref: torch.Tensor | None = None
    """(M, 3) the ego-frame reference points (per-RoI queries)."""


class FixedQueries(nn.Module):
    """PETR-style learnable queries: ``num`` reference points and contents, each attending to every RoI."""

    def __init__(self, num: int, dims: int):
        super().__init__()
        self.strategy = QUERY_STRATEGIES["fixed"]
        # PETR: the anchors uniform over the whole normalised range, used as they are (the head takes their logit);
        # a sigmoid on top of rand() would put them all in [0.5, 0.73], one corner of the scene.
        self.reference = nn.Parameter(torch.rand(num, 3))
        self.content = nn.Parameter(torch.zeros(num, dims))
        nn.init.normal_(self.content, std=0.02)

    def forward(self, rois: dict[str, torch.Tensor]) -> Queries:
        """rois: the sample's RoI dict (features (M, C, r, r), pos (M, C, r, r)) -> the queries and their keys."""
        M = rois["features"].shape[0]
        reference = self.reference.clamp(0.0, 1.0)
        pooled = rois["features"].mean(dim=(2, 3))
        keys = pooled[None] if M else pooled.new_zeros(1, 1, pooled.shape[1])
        key_pos = rois["pos"].mean(dim=(2, 3))[None] if M else keys.clone()
        return Queries(self.content, reference, keys, key_pos)


class RoIQueries(nn.Module):
    """One query per RoI: content from the mono generator's RoI embedding, the reference point by the strategy.

    The content is the mono embedding, not MASM's O_t: training the matching must not move the queries (the paper
    does not tie the two). With ``isolated`` (ours, ``model.stereo_isolated``) the detection loss reaches the mono
    prior as with mono queries (straight-through), not the gate or the sweep, which train on their own losses."""

    def __init__(self, strategy: str, dims: int, point_cloud_range, isolated: bool = False):
        super().__init__()
        self.strategy, self.reference_from = QUERY_STRATEGIES[strategy], strategy
        self.isolated = isolated and strategy == "mixed"
        self.coder = BoxCoder(point_cloud_range)
        self.content = nn.Linear(dims, dims)

    def reference_point(self, p_mono: torch.Tensor, p_stereo: torch.Tensor, confidence: torch.Tensor) -> torch.Tensor:
        """(M, 3) ego-frame reference points; p_stereo is p_mono where the RoI has no stereo history."""
        if self.reference_from == "mono":
            return p_mono
        if self.reference_from == "stereo":
            return p_stereo
        p_ref = fuse(p_stereo, p_mono, confidence)  # eq. 16
        if self.isolated:
            p_ref = p_ref.detach() + (p_mono - p_mono.detach())
        return p_ref

    def forward(
        self,
        embedding: torch.Tensor,
        p_mono: torch.Tensor,
        p_stereo: torch.Tensor,
        confidence: torch.Tensor,
        keys: Callable[[], KeySet],
        content_cue: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> Queries:
        """embedding (M, D) the mono generator's; keys builds the RoIs' key set; content_cue (ours, motion) maps the
        detached reference points to an addition to the content. Called in this order so that the autograd graph,
        hence every gradient's summation order, is the one the model always had."""
        p_ref = self.reference_point(p_mono, p_stereo, confidence)
        reference = self.coder.normalize_points(p_ref).clamp(0.0, 1.0)
        content = self.content(embedding)
        if content_cue is not None:
            content = content + content_cue(p_ref.detach())
        return Queries(content, reference, keys(), p_ref=p_ref)


def build_query_generator(
    strategy: str, dims: int, num_fixed: int, point_cloud_range, isolated: bool = False
) -> nn.Module:
    """The module of ``model.query``: ``FixedQueries`` or ``RoIQueries``."""
    if not query_strategy(strategy).per_roi:
        return FixedQueries(num_fixed, dims)
    return RoIQueries(strategy, dims, point_cloud_range, isolated)
