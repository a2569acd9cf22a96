"""StereoMV2D (Fig. 2), composed from the sub-modules passed to its constructor.

    images -> backbone + FPN -> 2D detector -> proposals -> RoIAlign (+ K_eq, PE)
      -> mono query generator -> p_mono
      -> MASM (A_t) -> RTSM (p_stereo) -> gating (c)            (queries that read the history)
      -> query generator (p_ref, eq. 16) -> sparse decoder -> heads -> boxes;  losses: eq. 21

The query generator (``smv2d.model.queries``, Table IV) is chosen once, by ``build_model``; oracles
(``smv2d.model.oracles``) are modules ``build_model`` swaps in for the link they replace. The 3D stage runs per
sample (the released code trains with batch 1 per GPU); the image stage runs on all views of the batch at once.
Each stage below keeps the order of its operations: the autograd graph, and so every summation order of the
gradients, is what it was before the stages were named (the demo's metrics are identical to every digit).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.ops import roi_align

from smv2d.model.backbone import feature_name, normalize_images
from smv2d.model.decoder import KeySet, correlated_rois
from smv2d.model.detector2d import select_proposals
from smv2d.model.geometry import apply_transform, camera_depth
from smv2d.model.head import BoxCoder, apply_heading_flip, postprocess
from smv2d.model.memory import FrameMemory, displacement_velocity, track_velocity
from smv2d.model.moving_head import moving_loss
from smv2d.model.roi_heading import heading_loss, ray_azimuth, resolve_direction
from smv2d.model.rtsm import StereoInputs, normalise_crops
from smv2d.model.supervision import NO_IDENTITY, RoITruth, matching_nll, matching_targets, roi_identities
from smv2d.utils.feature_store import FeatureStore
from smv2d.utils.lru import ByteBudgetLRU

EXTRA_LOSSES = ("loss_match", "loss_stereo_depth", "loss_gate", "loss_roi_heading", "loss_moving")
"""The 3D stage's losses beyond eq. 21's detection terms (ours), in the order they are added to loss_3d."""


def zero_output_mlp(inputs: int, dims: int) -> nn.Sequential:
    """A two-layer MLP whose output layer starts at zero: a cue added to the query content starts as a no-op."""
    mlp = nn.Sequential(nn.Linear(inputs, dims), nn.ReLU(inplace=True), nn.Linear(dims, dims))
    nn.init.zeros_(mlp[-1].weight)
    nn.init.zeros_(mlp[-1].bias)
    return mlp


@dataclass(frozen=True)
class LossWeights:
    """Weights of the 3D stage's extra losses (ours; 0 = off)."""

    matching: float = 0.0
    stereo_depth: float = 0.0
    gate: float = 0.0
    roi_heading: float = 0.0
    moving: float = 0.0

    def of(self, name: str) -> float:
        return {
            "loss_match": self.matching,
            "loss_stereo_depth": self.stereo_depth,
            "loss_gate": self.gate,
            "loss_roi_heading": self.roi_heading,
            "loss_moving": self.moving,
        }[name]


def _detections_bytes(views: list[dict[str, torch.Tensor]]) -> int:
    return sum(t.nbytes for d in views for t in d.values())


@dataclass(frozen=True)
class ModelOptions:
    """The model's settings that are not modules (from ``ModelConfig``; see its field docs)."""

    proposal_cfg: Any = None
    """The proposal rules (``select_proposals`` reads a ``ModelConfig``'s proposal_* fields)."""
    decoder_frames: str = "S"
    decoder_prev_rois: int = 4
    feature_stride: int = 16
    max_boxes: int = 300
    detach_matching: bool = False
    losses: LossWeights = field(default_factory=LossWeights)
    stereo_isolated: bool = False  # ours
    stereo_static_only: bool = False  # ours
    moving_threshold: float = 0.5  # ours (motion)
    track_velocity: bool = False  # ours (motion)
    motion_velocity: str = "predicted"  # ours (motion)
    oracle_velocity_noise: float = 0.0  # ours (motion)
    freeze_image_stage: bool = False  # ours
    freeze_detector2d: bool = False  # ours
    box_score: str = "3d"  # ours
    feature_cache_mb: int = 0  # ours (speed)
    symmetric_labels: tuple[int, ...] = ()


@dataclass
class Sample:
    """One sample's inputs to the 3D stage."""

    features: torch.Tensor  # (N, C, h, w) the feature level the 3D stage reads
    proposals: list[dict[str, torch.Tensor]]  # per view: boxes, scores, labels, is_gt
    intrinsics: torch.Tensor  # (N, 3, 3)
    cam_to_ego: torch.Tensor  # (N, 4, 4)
    ego_to_global: torch.Tensor  # (4, 4)
    timestamp: float
    scene: str
    image_size: tuple[int, int]  # (W, H)
    images: torch.Tensor  # (N, 3, H, W) uint8
    memory: FrameMemory | None  # the previous frame's (None at a scene start)
    gt: dict[str, Any] | None  # the 3D targets when the loss is computed
    truth: dict[str, Any] | None  # GT 2D boxes, indices, identities, centres (train and val; ``_truth``)


@dataclass
class TemporalBranch:
    """What the temporal-stereo branch gives the queries: the mono prior's defaults where a RoI has no history."""

    p_stereo: torch.Tensor  # (M, 3): RTSM's point where the RoI has history, else p_mono
    confidence: torch.Tensor  # (M,) the gate's c (0 without history)
    history: torch.Tensor  # (M,) bool: the RoI has a usable history
    matched_centre: torch.Tensor  # (M, 3) the matched previous centre in the current ego frame (ego motion alone)
    previous_track: torch.Tensor  # (M, 2) the matched RoI's track velocity (ours, motion)
    previous_known: torch.Tensor  # (M,) bool: it is measured
    dt: float = 1.0
    A: torch.Tensor | None = None  # (M, M'+1) the association
    E: torch.Tensor | None = None  # (4, 4) ego motion t-1 -> t
    moving_logits: torch.Tensor | None = None  # (M,) the moving head's (ours)


class StereoMV2D(nn.Module):
    def __init__(
        self,
        backbone,
        detector2d,
        roi_features,
        mono_generator,
        masm,
        rtsm,
        gate,
        queries,
        decoder,
        head,
        loss,
        options: ModelOptions,
        roi_heading: nn.Module | None = None,
        moving_head: nn.Module | None = None,
        feature_store: FeatureStore | None = None,
    ):
        super().__init__()
        o = self.options = options
        self.backbone, self.detector2d, self.roi_features = backbone, detector2d, roi_features
        self.mono_generator, self.masm, self.rtsm, self.gate = mono_generator, masm, rtsm, gate
        self.decoder, self.head, self.loss = decoder, head, loss
        self.queries = queries  # registered here: its parameters follow the loss's, as they always have
        self.roi_heading = roi_heading  # ours (model.roi_heading_loss_weight): the heading the RoI's appearance shows
        self.moving_head = moving_head  # ours (model.moving_head_loss_weight): which RoIs move
        self.level = feature_name(o.feature_stride)
        self.stereo_static_only = o.stereo_static_only and moving_head is not None
        self.moving_logit_threshold = math.log(o.moving_threshold / (1 - o.moving_threshold))  # sigmoid(l) <= t
        self.register_buffer("symmetric_labels", torch.tensor(o.symmetric_labels, dtype=torch.long), persistent=False)
        if o.track_velocity:  # ours: the query reads a tracker's velocity; zero at the start (the S-config's query)
            self.track_input = zero_output_mlp(6, decoder.dims)
        self.uses_history = queries.strategy.reads_history or o.decoder_frames == "T"
        self.freeze_image_stage = o.freeze_image_stage  # ours: see ModelConfig.freeze_image_stage
        if o.freeze_image_stage:
            self.backbone.requires_grad_(False)
            self.backbone.eval()
        self.freeze_detector2d = o.freeze_detector2d  # ours: see ModelConfig.freeze_detector2d
        if o.freeze_detector2d:
            self.detector2d.requires_grad_(False)
            self.detector2d.eval()
        # a frozen detector's detections of the training samples, by sample token (a few KB each)
        self.detection_cache = ByteBudgetLRU(64, _detections_bytes) if o.freeze_detector2d else None
        self.feature_cache = (
            ByteBudgetLRU(o.feature_cache_mb, lambda f: sum(t.nbytes for t in f.values()))
            if o.feature_cache_mb > 0
            else None
        )
        self.feature_store = feature_store  # ours (speed): a FeatureStore shared between runs, or None
        self.stored_features_at_eval = False  # ours (speed): evaluation reads / writes the store too (no FPS then)

    def train(self, mode: bool = True) -> "StereoMV2D":
        super().train(mode)
        if self.freeze_image_stage:
            self.backbone.eval()  # fixed BatchNorm statistics: the features are a function of the image alone
        if self.freeze_detector2d:
            self.detector2d.eval()  # its inference path, as at test time
        return self

    def image_features(self, current: dict[str, Any]) -> dict[str, torch.Tensor]:
        """Backbone + FPN on every view of the batch: (B*N, C, h, w) per level. A frozen image stage runs without
        gradient, and in training once per sample: kept in RAM with ``feature_cache_mb`` (keyed by sample token and
        image size) and on disk, shared between runs, with a ``feature_store`` (``model.feature_cache_dir``); at
        evaluation only with ``stored_features_at_eval`` (``smv2d eval --stored-features``)."""
        images = current["images"]

        def run() -> dict[str, torch.Tensor]:
            return self.backbone(normalize_images(images.flatten(0, 1)))

        if not self.freeze_image_stage:
            return run()
        with torch.no_grad():
            if (not self.training and not self.stored_features_at_eval) or (
                self.feature_cache is None and self.feature_store is None
            ):
                return run()  # evaluation sees each sample once, and its FPS counts the image stage
            if self.feature_store is not None:
                self.feature_store.bind(self.backbone)  # once: the frozen weights name the store's folder
            keys = [(token, tuple(images.shape[-2:])) for token in current["token"]]
            found = [self._kept_features(key) for key in keys]
            if any(f is None for f in found):
                features = run()
                N = images.shape[1]
                for b, (key, f) in enumerate(zip(keys, found)):
                    if f is None:
                        self._keep_features(
                            key, {name: level[b * N : (b + 1) * N].clone() for name, level in features.items()}
                        )
                return features
            return OrderedDict((name, torch.cat([f[name] for f in found]).to(images.device)) for name in found[0])

    def _kept_features(self, key: tuple[str, tuple[int, int]]) -> dict[str, torch.Tensor] | None:
        found = self.feature_cache.lookup(key) if self.feature_cache is not None else None
        if found is None and self.feature_store is not None:
            found = self.feature_store.lookup(key[0])
            if found is not None and self.feature_cache is not None:
                self.feature_cache.put(key, found)
        return found

    def _keep_features(self, key: tuple[str, tuple[int, int]], features: dict[str, torch.Tensor]) -> None:
        if self.feature_cache is not None:
            self.feature_cache.put(key, features)
        if self.feature_store is not None:
            self.feature_store.put(key[0], features)

    # -- the whole batch ------------------------------------------------------------------
    def forward(
        self,
        batch: dict[str, Any],
        memory: list[FrameMemory | None] | None = None,
        compute_loss: bool | None = None,
        detector_only: bool = False,
    ) -> dict[str, Any]:
        """batch: ``smv2d.data.loader.collate`` output; memory: per sample the previous frame's memory
        (None at a scene start). Returns losses (when training), detections, the new memory and per-RoI
        diagnostics (p_mono, p_stereo, confidence); ``detections2d``: the 2D detector's raw detections per view.
        ``detector_only`` (ours, ``train.detector_pretrain_iters``): the image stage and the 2D detector alone, their
        2D losses as the loss; no 3D stage, no memory."""
        compute_loss = self.training if compute_loss is None else compute_loss
        cur = batch["current"]
        B, N = cur["images"].shape[:2]
        H, W = cur["images"].shape[-2:]
        features = self.image_features(cur)
        detections2d, losses = self._detect(features, batch, (W, H), compute_loss)
        targets = self._targets(batch) if compute_loss else None
        proposals = select_proposals(detections2d, targets, self.options.proposal_cfg)
        memory = memory or [None] * B
        outputs = {"detections": [], "memory": [], "aux": [], "detections2d": detections2d}
        if detector_only:
            losses["loss"] = sum(v for k, v in losses.items() if k.endswith("2d"))
            return {**outputs, "memory": [None] * B, "losses": losses, "proposals": proposals}
        loss_3d = []
        for b in range(B):
            sample = self._sample(
                Sample(
                    features[self.level][b * N : (b + 1) * N],
                    proposals[b * N : (b + 1) * N],
                    cur["intrinsics"][b],
                    cur["cam_to_ego"][b],
                    cur["ego_to_global"][b],
                    float(cur["timestamp"][b]),
                    cur["scene"][b],
                    (W, H),
                    cur["images"][b],
                    memory[b],
                    batch["gt"][b] if compute_loss else None,
                    self._truth(batch, b),
                )
            )
            outputs["detections"].append(sample["detections"])
            outputs["memory"].append(sample["memory"])
            outputs["aux"].append(sample["aux"])
            if compute_loss:
                loss_3d.append(sample["losses"])
        if compute_loss:
            for key in loss_3d[0]:
                losses[key] = torch.stack([l[key] for l in loss_3d]).mean()
            losses["loss"] = sum(v for k, v in losses.items() if k.endswith("2d")) + losses["loss_3d"]  # eq. 21
        outputs["losses"] = losses
        return outputs

    @staticmethod
    def _targets(batch: dict[str, Any]) -> list[dict[str, torch.Tensor]]:
        """The GT 2D boxes and labels of every view of the batch, in view order."""
        B, N = batch["current"]["images"].shape[:2]
        return [
            {"boxes": batch["boxes2d"][b][v], "labels": batch["labels2d"][b][v]} for b in range(B) for v in range(N)
        ]

    def _detect(
        self, features: dict[str, torch.Tensor], batch: dict[str, Any], image_size: tuple[int, int], compute_loss: bool
    ) -> tuple[list[dict[str, torch.Tensor]], dict[str, torch.Tensor]]:
        """The 2D detector on every view -> per view its detections, and its 2D losses. An oracle detector
        (``reads_ground_truth``) reads the GT 2D boxes at inference too; a frozen one (``freeze_detector2d``, ours)
        runs its inference path without gradient, once per training sample (kept by sample token)."""
        oracle = getattr(self.detector2d, "reads_ground_truth", False)
        targets = self._targets(batch)
        if self.freeze_detector2d:
            return self._frozen_detections(features, batch["current"], image_size), {}
        if compute_loss or not self.detector2d.training:
            return self.detector2d(features, image_size, targets if (compute_loss or oracle) else None)
        self.detector2d.eval()  # e.g. the previous frame of pair mode: the detector's inference path, no loss
        detections, _ = self.detector2d(features, image_size, targets if oracle else None)
        self.detector2d.train()
        return detections, {}

    @torch.no_grad()
    def _frozen_detections(self, features, current: dict[str, Any], image_size) -> list[dict[str, torch.Tensor]]:
        images = current["images"]
        N = images.shape[1]
        if not self.training:
            return self.detector2d(features, image_size, None)[0]
        keys = [(token, tuple(images.shape[-2:])) for token in current["token"]]
        found = [self.detection_cache.lookup(key) for key in keys]
        if any(f is None for f in found):
            detections = self.detector2d(features, image_size, None)[0]
            for b, key in enumerate(keys):
                self.detection_cache.put(key, detections[b * N : (b + 1) * N])
            return detections
        return [d for f in found for d in f]

    @torch.no_grad()
    def memory_from_previous(self, batch: dict[str, Any]) -> list[FrameMemory | None]:
        """Pair mode: run each sample's previous frame (loaded with ``previous_images=True``) without
        gradients and return its memory (None where the sample starts a scene). A previous frame that carries
        its own previous frame (``previous_history``, ours) is run with that frame's memory, as when streaming."""
        return self._memory_of(batch["previous"])

    def _memory_of(self, frames: list[dict[str, Any] | None]) -> list[FrameMemory | None]:
        memory: list[FrameMemory | None] = [None] * len(frames)
        present = [b for b, p in enumerate(frames) if p is not None]
        if not present:
            return memory
        frames = [frames[b] for b in present]
        earlier = [f.get("previous") for f in frames]
        earlier_memory = self._memory_of(earlier) if any(e is not None for e in earlier) else None
        skip = ("boxes2d", "labels2d", "boxes2d_index", "gt", "previous")
        sub = {
            "current": {
                k: (
                    [f[k] for f in frames] if not torch.is_tensor(frames[0][k]) else torch.stack([f[k] for f in frames])
                )
                for k in frames[0]
                if k not in skip
            },
            "boxes2d": [f["boxes2d"] for f in frames],
            "labels2d": [f["labels2d"] for f in frames],
            "boxes2d_index": [f.get("boxes2d_index") for f in frames],
            "gt": [f.get("gt") for f in frames],
        }
        sub["current"]["timestamp"] = [f["timestamp"] for f in frames]
        out = self(sub, earlier_memory, compute_loss=False)
        for b, m in zip(present, out["memory"]):
            memory[b] = m
        return memory

    @staticmethod
    def _truth(batch: dict[str, Any], b: int) -> dict[str, Any] | None:
        """The GT 2D boxes, their GT indices, track identities and centres of sample b, where the batch has
        them (train and val; not at test time): the identities of the RoIs (ours: supervision, oracles,
        diagnostics). None without them."""
        gt = batch["gt"][b] if batch.get("gt") else None
        index = batch.get("boxes2d_index", [None] * (b + 1))[b]
        if gt is None or index is None or "instance" not in gt:
            return None
        return {
            "boxes2d": batch["boxes2d"][b],
            "index2d": index,
            "instance": gt["instance"],
            "centers": gt["centers"],
            "velocities": gt.get("velocities"),
            "labels": gt.get("labels"),
        }

    # -- one sample's 3D stage --------------------------------------------------------------
    def _sample(self, s: Sample) -> dict[str, Any]:
        rois = self._rois(s)  # eq. 1, 10-11
        # ours (model.stereo_isolated): the temporal-stereo branch reads the RoI features without gradient, so the
        # image stage trains from the detection losses alone, as with mono queries
        stereo_rois = {**rois, "features": rois["features"].detach()} if self.options.stereo_isolated else rois
        embeddings = self.masm.embed(stereo_rois["features"])  # O_t
        mono = self.mono_generator(rois["features"], rois["Keq"], rois["cam_to_ego"], rois["boxes"])
        truth: RoITruth = rois["truth"]
        aux: dict[str, torch.Tensor] = {
            "boxes": rois["boxes"],
            "views": rois["views"],
            "scores2d": torch.cat([p["scores"] for p in s.proposals]),
            "labels2d": torch.cat([p["labels"] for p in s.proposals]),
            "p_mono": mono["p_mono"].detach(),
            "gt_index": truth.gt_index,
            "identity": truth.identity,
        }
        losses: dict[str, torch.Tensor] = {}
        roi_heading = self._roi_heading(s, rois, truth, aux, losses)
        has_memory = s.memory is not None and len(s.memory) > 0 and s.memory.scene == s.scene
        branch = self._mono_branch(mono["p_mono"])
        if has_memory and self.uses_history and len(rois["boxes"]) > 0:
            branch = self._temporal_branch(s, rois, stereo_rois, embeddings, mono, truth, aux, losses)
        if self.moving_head is not None:
            self._moving_without_memory(s, rois, mono, truth, branch, aux, losses)
        queries = self._queries(s, rois, mono, branch, has_memory, aux)
        if queries.reference.shape[0] == 0:
            layers = torch.zeros(len(self.decoder.layers), 0, self.decoder.dims, device=queries.reference.device)
        else:
            keys, key_pos = queries.keys, queries.key_pos
            layers = self.decoder(queries.content, queries.reference, keys, key_pos, None)
        out = self.head(layers, queries.reference)
        result: dict[str, Any] = {"aux": aux}
        if s.gt is not None:
            result["losses"] = self._losses(out, s.gt, losses)
        result["detections"], centres, velocities = self._boxes(out, roi_heading, rois, mono, aux)
        result["memory"] = self._frame_memory(s, rois, embeddings, branch, truth, centres, velocities)
        return result

    def _rois(self, s: Sample) -> dict[str, Any]:
        """RoIAlign + K_eq + PE of the proposals (eq. 1, 10-11); ours: their normalised image crops
        (``model.stereo_pixels``) and what the ground truth says of them (``RoITruth``)."""
        boxes = torch.cat([p["boxes"] for p in s.proposals])
        views = torch.cat(
            [
                torch.full((len(p["boxes"]),), v, dtype=torch.long, device=boxes.device)
                for v, p in enumerate(s.proposals)
            ]
        )
        rois = self.roi_features(s.features, boxes, views, s.intrinsics, s.cam_to_ego)
        rois["pixels"] = None
        if self.rtsm.pixels:  # ours: normalised image crops of the RoIs for the photometric cost
            crops = roi_align(
                s.images.float() / 255.0,
                torch.cat([views[:, None].to(boxes.dtype), boxes], dim=1),
                output_size=self.rtsm.roi_size,
                spatial_scale=1.0,
                sampling_ratio=2,
                aligned=True,
            )
            rois["pixels"] = normalise_crops(crops) if len(boxes) else crops
        rois["truth"] = self._roi_truth(s.truth, rois)
        return rois

    @staticmethod
    def _roi_truth(truth: dict[str, Any] | None, rois: dict[str, torch.Tensor]) -> RoITruth:
        """Each RoI's GT object (IoU >= 0.5 with its GT 2D box), identity and camera depth; -1 / NaN without."""
        boxes, views = rois["boxes"], rois["views"]
        if truth is None:
            none = torch.full((boxes.shape[0],), NO_IDENTITY, dtype=torch.long, device=boxes.device)
            return RoITruth(none, none, torch.full(none.shape, float("nan"), device=boxes.device))
        gt_index, identity = roi_identities(boxes, views, truth["boxes2d"], truth["index2d"], truth["instance"])
        depth = torch.full(gt_index.shape, float("nan"), device=gt_index.device)
        if (gt_index >= 0).any():
            centres = truth["centers"].to(depth)[gt_index.clamp(min=0)]
            depth = torch.where(gt_index >= 0, camera_depth(centres, rois["cam_to_ego"]), depth)
        return RoITruth(gt_index, identity, depth, truth.get("velocities"))

    def _roi_heading(self, s: Sample, rois, truth: RoITruth, aux, losses) -> torch.Tensor | None:
        """Ours (``model.roi_heading_loss_weight``): the allocentric heading the RoI's appearance shows."""
        if self.roi_heading is None:
            return None
        boxes, gt_index, M = rois["boxes"], truth.gt_index, len(rois["boxes"])
        roi_heading = self.roi_heading(rois["features"])
        aux["roi_heading"] = roi_heading.detach()
        labels = s.gt["labels"] if s.gt is not None else (s.truth or {}).get("labels")
        g = gt_index.clamp(min=0)
        if labels is not None:  # the RoIs of an object with a front and a back (diagnostics, the loss)
            directed = (
                (gt_index >= 0) & ~torch.isin(labels.to(boxes.device)[g], self.symmetric_labels)
                if len(labels)
                else gt_index >= 0
            )
            aux["heading_directed"] = directed
        if s.gt is not None:
            gt = s.gt
            losses["loss_roi_heading"] = self.options.losses.roi_heading * heading_loss(
                roi_heading,
                gt["yaws"].to(boxes)[g] if len(gt["yaws"]) else boxes.new_zeros(M),
                gt["centers"].to(boxes)[g] if len(gt["centers"]) else boxes.new_zeros(M, 3),
                rois["cam_to_ego"],
                directed,
            )
        return roi_heading

    @staticmethod
    def _mono_branch(p_mono: torch.Tensor) -> TemporalBranch:
        """No history: every RoI keeps the mono prior."""
        M = p_mono.shape[0]
        history = torch.zeros(M, dtype=torch.bool, device=p_mono.device)
        return TemporalBranch(
            p_mono,
            torch.zeros(M, device=p_mono.device),
            history,
            p_mono.new_zeros(M, 3),
            p_mono.new_zeros(M, 2),
            history.clone(),
        )

    # -- the temporal-stereo branch: MASM -> RTSM -> gate -----------------------------------------
    def _temporal_branch(
        self, s: Sample, rois, stereo_rois, embeddings, mono, truth: RoITruth, aux, losses
    ) -> TemporalBranch:
        memory, p_mono = s.memory, mono["p_mono"]
        E, dt = memory.ego_motion(s.ego_to_global), s.timestamp - memory.timestamp
        A, aligned = self._match(embeddings, memory, E, dt, p_mono, truth, s.gt, losses)  # eq. 2-8
        stereo = self._sweep(A, aligned, stereo_rois, rois, mono, memory, E, dt, s, truth)  # eq. 9-15
        history = stereo["history"]
        # the matched previous centre moved into the current ego frame by the ego motion alone (eq. 3
        # without motion compensation): (centre_t - it) / dt is a tracker's velocity
        matched_centre = apply_transform(E, memory.centers[stereo["matched"]]).detach()
        moving_logits = None
        if self.moving_head is not None:  # ours: the displacement from the matched previous centre is one cue
            moving_logits = self._moving_logits(mono, rois, matched_centre, dt, stereo, truth)
        if self.stereo_static_only:  # ours: the sweep reads a static world; the RoIs called moving keep mono
            history = history & (moving_logits <= self.moving_logit_threshold)
        previous_track, previous_known = p_mono.new_zeros(len(p_mono), 2), torch.zeros_like(history)
        if memory.track_velocities is not None:
            previous_track = memory.track_velocities[stereo["matched"]]
            previous_known = memory.track_known[stereo["matched"]] & history
        moving_prob = moving_logits.sigmoid() if moving_logits is not None else None
        gate = self.gate(A, stereo_rois["features"], memory.features, embeddings, memory.embeddings, history,
                         stereo["sweep_statistics"], memory.velocities, moving_prob)  # eq. 17-20  # fmt: skip
        p_stereo = torch.where(history[:, None], stereo["p_stereo"], p_mono)
        branch = TemporalBranch(p_stereo, gate["confidence"], history, matched_centre, previous_track, previous_known,
                                dt, A, E, moving_logits)  # fmt: skip
        if s.gt is not None:
            self._branch_losses(stereo, branch, memory, mono, rois, truth, losses)
        self._branch_diagnostics(stereo, branch, memory, truth, aux)
        return branch

    def _branch_diagnostics(self, stereo, branch: TemporalBranch, memory, truth: RoITruth, aux) -> None:
        """What the branch did per RoI, for ``smv2d eval``'s temporal-stereo diagnostics (all detached)."""
        previous_ids = self._previous_identities(memory, branch.history.device)
        matched, M = stereo["matched"], len(branch.history)
        aux.update(
            p_stereo=branch.p_stereo.detach(), confidence=branch.confidence.detach(),
            stereo_depth=stereo["depth"].detach(), matched=matched, A=branch.A.detach(), history=branch.history,
            prior_depth=stereo["prior_depth"].detach(), p_prior=stereo["p_prior"].detach(),
            window=stereo["window"].detach(), parallax=stereo["parallax"], matched_identity=previous_ids[matched],
            matched_speed=memory.velocities[matched].detach().norm(dim=1), matched_centre=branch.matched_centre,
            dt=torch.full((M,), branch.dt, device=branch.history.device),
            identity_in_memory=(truth.identity >= 0) & (truth.identity[:, None] == previous_ids[None, :]).any(dim=1),
        )  # fmt: skip

    @staticmethod
    def _previous_identities(memory: FrameMemory, device) -> torch.Tensor:
        return (
            memory.identities
            if memory.identities is not None
            else torch.full((len(memory),), NO_IDENTITY, dtype=torch.long, device=device)
        )

    def _match(self, embeddings, memory, E, dt, p_mono, truth: RoITruth, gt, losses):
        """MASM (eq. 2-8; or the oracle) -> A_t and the aligned history points; ours: its supervised loss."""
        match = self.masm(embeddings, memory, E, dt, p_mono, truth=truth)
        A = match["A"]
        if self.masm.trainable:
            if self.options.losses.matching > 0 and gt is not None:  # ours: supervised matching
                targets, rows = matching_targets(truth.identity, self._previous_identities(memory, A.device))
                losses["loss_match"] = self.options.losses.matching * matching_nll(A, targets, rows)
            if self.options.detach_matching:  # released code: no detection-loss gradient reaches the matching
                A = A.detach()
        return A, match["aligned"]

    def _sweep(self, A, aligned, stereo_rois, rois, mono, memory, E, dt, s: Sample, truth: RoITruth):
        """RTSM (eq. 9-15; or the oracle prior): the sweep around the temporal prior -> p_stereo."""
        shift = memory.motion_shift(dt) if self.masm.motion_compensation else None
        photo = None
        if self.rtsm.zncc_image:  # ours: the ZNCC samples the full images
            photo = {"images": s.images.float() / 255.0, "intrinsics": s.intrinsics, "views": rois["views"]}
        inputs = StereoInputs(
            A=A,
            aligned=aligned,
            current=stereo_rois,
            previous=memory,
            E=E,
            object_shift=shift,
            mono_uv=mono["uv"].detach() if self.options.stereo_isolated else mono["uv"],
            pixels=rois["pixels"],
            mono_depth=camera_depth(mono["p_mono"].detach(), rois["cam_to_ego"]),
            photo=photo,
        )
        return self.rtsm(inputs, truth=truth)

    def _moving_logits(self, mono, rois, matched_centre, dt, stereo, truth: RoITruth) -> torch.Tensor:
        """Ours: (M,) the moving head's logits from the mono embedding and position, the displacement from the
        matched previous centre and, with ``moving_head_sweep``, the sweep's evidence."""
        p_mono = mono["p_mono"]
        displacement = displacement_velocity(p_mono, matched_centre, dt)
        evidence = None
        if self.moving_head.sweep:  # ours (model.moving_head_sweep): the static-world sweep's verdict
            azimuth = ray_azimuth(p_mono.detach(), rois["cam_to_ego"])
            mono_depth = camera_depth(p_mono.detach(), rois["cam_to_ego"])
            motion = self.rtsm.motion_evidence(
                stereo["zncc"],
                stereo["hypotheses"],
                stereo["prior_depth"],
                mono_depth.clamp(min=self.rtsm.min_depth),
                stereo["depth"],
            )
            evidence = torch.cat([motion, azimuth.sin()[:, None], azimuth.cos()[:, None]], dim=1)
        return self.moving_head(
            mono["embedding"], p_mono, displacement, stereo["real_match"], rois["features"], evidence, truth=truth
        )

    def _branch_losses(self, stereo, branch: TemporalBranch, memory, mono, rois, truth: RoITruth, losses) -> None:
        """Ours: the sweep's depth against the GT depth, and the gate against "stereo is closer than mono"."""
        w, history, gt_depth = self.options.losses, branch.history, truth.depth
        if w.stereo_depth > 0:  # ours: direct depth supervision
            previous_ids = self._previous_identities(memory, history.device)
            right = (
                history
                & (truth.identity >= 0)
                & (previous_ids[stereo["matched"]] == truth.identity)
                & torch.isfinite(gt_depth)
            )
            # select before the arithmetic: a NaN depth (no GT box) would give NaN gradients even masked
            d, target = stereo["soft_depth"][right], gt_depth[right]
            err = (
                ((d - target).abs() / target.clamp(min=1.0)).mean() if right.any() else stereo["soft_depth"].sum() * 0.0
            )
            losses["loss_stereo_depth"] = w.stereo_depth * err
        if w.gate > 0:  # ours: c learns whether stereo beats mono
            confidence = branch.confidence
            mono_depth = camera_depth(mono["p_mono"].detach(), rois["cam_to_ego"])
            known = history & torch.isfinite(gt_depth)
            closer = ((stereo["depth"] - gt_depth).abs() < (mono_depth - gt_depth).abs()).to(confidence)
            bce = (
                F.binary_cross_entropy(confidence[known].clamp(1e-4, 1 - 1e-4), closer[known].detach())
                if known.any()
                else confidence.sum() * 0.0
            )
            losses["loss_gate"] = w.gate * bce

    def _moving_without_memory(
        self, s: Sample, rois, mono, truth: RoITruth, branch: TemporalBranch, aux, losses
    ) -> None:
        """Ours: the moving head where the branch did not run (position and appearance only), and its loss."""
        p_mono = mono["p_mono"]
        if branch.moving_logits is None:  # no memory: position and appearance only
            branch.moving_logits = self.moving_head(
                mono["embedding"],
                p_mono,
                p_mono.new_zeros(len(p_mono), 2),
                branch.history,
                rois["features"],
                truth=truth,
            )
        aux["moving_prob"] = branch.moving_logits.sigmoid().detach()
        if s.gt is not None and self.moving_head.trainable:
            gt = s.gt
            losses["loss_moving"] = self.options.losses.moving * moving_loss(
                branch.moving_logits, gt["velocities"] if "velocities" in gt else p_mono.new_zeros(0, 2), truth.gt_index
            )

    # -- queries, decoder, heads ------------------------------------------------------------------
    def _queries(self, s: Sample, rois, mono, branch: TemporalBranch, has_memory: bool, aux):
        """The query generator (Table IV): fixed queries, or one per RoI at its reference point."""
        if not self.queries.strategy.per_roi:
            queries = self.queries(rois)
        else:
            cue = self._track_cue(branch) if self.options.track_velocity else None
            queries = self.queries(
                mono["embedding"],
                mono["p_mono"],
                branch.p_stereo,
                branch.confidence,
                keys=lambda: self._keys(
                    rois, s.intrinsics, s.cam_to_ego, s.image_size, s.memory if has_memory else None, branch.A, branch.E
                ),
                content_cue=cue,
            )
            aux["p_ref"] = queries.p_ref.detach()
        aux["reference"] = queries.reference.detach()
        return queries

    def _track_cue(self, branch: TemporalBranch):
        """Ours (``model.track_velocity``): what a tracker knows of the RoI's motion (m/s / 10; 0 without history)."""
        history = branch.history

        def cue(p_ref: torch.Tensor) -> torch.Tensor:
            moved = displacement_velocity(p_ref, branch.matched_centre, branch.dt)
            x = torch.cat(
                [
                    moved / 10.0,
                    branch.previous_track / 10.0,
                    branch.previous_known[:, None].to(moved),
                    history[:, None].to(moved),
                ],
                dim=1,
            ) * history[:, None].to(moved)
            return self.track_input(x)

        return cue

    def _keys(self, rois, K, c2e, image_size, memory, A, E) -> KeySet:
        """Per query: its own RoI's tokens and those of its correlated RoIs (one per other view);
        T-config: also its top matched previous RoIs (their PE recomputed in the current ego frame)."""
        feats, pos = rois["features"], rois["pos"]
        M, C, r, _ = feats.shape
        corr = correlated_rois(rois["boxes"], rois["views"], rois["Keq"], rois["cam_to_ego"], K, c2e, image_size, r)
        corr[torch.arange(M), rois["views"]] = torch.arange(M, device=corr.device)  # own RoI in its own view
        tok = feats.flatten(2).transpose(1, 2)  # (M, r*r, C)
        tok_pos = pos.flatten(2).transpose(1, 2)
        index, mask = corr.clamp(min=0), corr < 0
        if self.options.decoder_frames == "T" and memory is not None and A is not None:
            k = min(self.options.decoder_prev_rois, len(memory))
            weight, idx = A[:, :-1].topk(k, dim=1)
            prev_tok = memory.features.flatten(2).transpose(1, 2)
            prev_pos = (
                self.roi_features.position_embedding(memory.Keq, E @ memory.cam_to_ego).flatten(2).transpose(1, 2)
            )
            tok, tok_pos = torch.cat([tok, prev_tok]), torch.cat([tok_pos, prev_pos])
            index, mask = torch.cat([index, M + idx], dim=1), torch.cat([mask, weight < 1e-3], dim=1)
        return KeySet(tok, tok_pos, index, mask)

    def _losses(self, out, gt, extra: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Eq. 21's 3D terms, plus ours (0 where a loss is on but had nothing to read, e.g. no history)."""
        losses = self.loss(out.cls_logits, out.boxes, gt, flip_logits=out.flip_logits)
        for name in EXTRA_LOSSES:
            if name in extra or self._uses_loss(name):
                value = extra.get(name, out.boxes.sum() * 0.0)
                losses[name] = value
                losses["loss_3d"] = losses["loss_3d"] + value
        return losses

    def _uses_loss(self, name: str) -> bool:
        weight = self.options.losses.of(name)
        if name in ("loss_roi_heading", "loss_moving"):
            return weight > 0
        return weight > 0 and self.uses_history and not (name == "loss_match" and not self.masm.trainable)

    def _boxes(self, out, roi_heading, rois, mono, aux):
        """The last layer's boxes (heading resolved, ours) -> the sample's detections, and per query its centre
        and velocity (per-RoI queries; the mono prior and 0 for fixed queries) for the memory."""
        per_roi = self.queries.strategy.per_roi
        final = apply_heading_flip(
            out.boxes[-1].detach(), None if out.flip_logits is None else out.flip_logits[-1].detach()
        )
        if roi_heading is not None and per_roi:  # one query per RoI
            final = resolve_direction(final, roi_heading.detach(), rois["cam_to_ego"])
        query_scores = aux["scores2d"] if per_roi and self.options.box_score == "3d_x_2d" else None  # ours
        detections = postprocess(out.cls_logits[-1].detach(), final, self.options.max_boxes, query_scores=query_scores)
        decoded = BoxCoder.to_boxes(final)
        p_mono = mono["p_mono"]
        centres = decoded["centers"] if per_roi else p_mono.detach()
        velocities = decoded["velocities"] if per_roi else p_mono.new_zeros(len(p_mono), 2)
        if per_roi:
            aux.update(centre=centres, velocity=velocities)
        return detections, centres, velocities

    def _frame_memory(
        self, s: Sample, rois, embeddings, branch: TemporalBranch, truth: RoITruth, centres, velocities
    ) -> FrameMemory:
        """What this frame leaves for the next (all detached)."""
        o = self.options
        track, known = (
            track_velocity(
                centres, branch.matched_centre, branch.previous_track, branch.previous_known, branch.history, branch.dt
            )
            if o.track_velocity or o.motion_velocity == "track"
            else (None, None)
        )
        full_images = self.rtsm.zncc_image
        return FrameMemory(
            centers=centres,
            velocities=velocities,
            embeddings=embeddings.detach(),
            features=rois["features"].detach(),
            Keq=rois["Keq"].detach(),
            cam_to_ego=rois["cam_to_ego"].detach(),
            boxes=rois["boxes"].detach(),
            views=rois["views"],
            image_size=s.image_size,
            ego_to_global=s.ego_to_global.detach(),
            timestamp=s.timestamp,
            scene=s.scene,
            identities=truth.identity,
            pixels=rois["pixels"],
            images=s.images if full_images else None,
            intrinsics=s.intrinsics if full_images else None,
            track_velocities=track,
            track_known=known,
            motion_velocities=self._motion_velocities(velocities, track, known, truth),
        )

    def _motion_velocities(self, velocities, track, known, truth: RoITruth) -> torch.Tensor | None:
        """Ours (``model.motion_velocity``): the velocities the next frame's motion compensation follows, None =
        the decoded ones. `track`: the tracker's where the RoI had history; `oracle`: the GT object's."""
        o, gt_index = self.options, truth.gt_index
        if o.motion_velocity == "track" and track is not None:
            return torch.where(known[:, None], track, velocities).detach()
        if o.motion_velocity == "oracle" and truth.velocities is not None and (gt_index >= 0).any():
            gt_v = truth.velocities.to(velocities)[gt_index.clamp(min=0), :2]
            gt_v = gt_v + o.oracle_velocity_noise * torch.randn_like(gt_v)
            usable = (gt_index >= 0)[:, None] & torch.isfinite(gt_v)
            return torch.where(usable, gt_v, velocities).detach()
        return None
