"""StereoMV2D (Fig. 2), composed from the sub-modules passed to its constructor.

    images -> backbone + FPN -> 2D detector -> proposals -> RoIAlign (+ K_eq, PE)
      -> mono query generator -> p_mono
      -> MASM (A_t) -> RTSM (p_stereo) -> gating (c) -> p_ref            (query = mixed)
      -> sparse decoder -> heads -> boxes;  losses: eq. 21

Query strategies (Table IV): ``fixed`` (learnable reference points, PETR style, attending to every
RoI), ``mono`` (p_mono), ``stereo`` (p_stereo where the RoI has history, else p_mono; no gating),
``mixed`` (the gated fusion, eq. 16). The 3D stage runs per sample (the released code trains with
batch 1 per GPU); the image stage runs on all views of the batch at once.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.ops import roi_align

from smv2d.model.backbone import feature_name, normalize_images
from smv2d.model.decoder import KeySet, correlated_rois
from smv2d.model.detector2d import select_proposals
from smv2d.model.gating import fuse, view_context
from smv2d.model.head import BoxCoder, apply_heading_flip, postprocess
from smv2d.model.geometry import apply_transform, camera_depth
from smv2d.model.memory import FrameMemory, displacement_velocity, track_velocity
from smv2d.model.moving_head import moving_loss, moving_targets
from smv2d.model.roi_heading import heading_loss, ray_azimuth, resolve_direction
from smv2d.model.rtsm import normalise_crops
from smv2d.model.supervision import NO_IDENTITY, matching_nll, matching_targets, oracle_assignment, roi_identities
from smv2d.utils.feature_store import FeatureStore
from smv2d.utils.lru import ByteBudgetLRU


def zero_output_mlp(inputs: int, dims: int) -> nn.Sequential:
    """A two-layer MLP whose output layer starts at zero: a cue added to the query content starts as a no-op."""
    mlp = nn.Sequential(nn.Linear(inputs, dims), nn.ReLU(inplace=True), nn.Linear(dims, dims))
    nn.init.zeros_(mlp[-1].weight)
    nn.init.zeros_(mlp[-1].bias)
    return mlp


class StereoMV2D(nn.Module):
    def __init__(self, backbone, detector2d, roi_features, mono_generator, masm, rtsm, gate, decoder, head, loss,
                 *, proposal_cfg, query: str = "mixed", num_fixed_queries: int = 900, decoder_frames: str = "S",
                 decoder_prev_rois: int = 4, feature_stride: int = 16, max_boxes: int = 300,
                 point_cloud_range=(-51.2, -51.2, -5.0, 51.2, 51.2, 3.0), detach_matching: bool = False,
                 matching_loss_weight: float = 0.0, stereo_depth_loss_weight: float = 0.0,
                 gate_loss_weight: float = 0.0, oracle_matching: bool = False, oracle_prior_noise: float = -1.0,
                 track_velocity: bool = False, motion_velocity: str = "predicted",
                 oracle_velocity_noise: float = 0.0, freeze_image_stage: bool = False, feature_cache_mb: int = 0,
                 feature_store: FeatureStore | None = None, roi_heading: nn.Module | None = None,
                 roi_heading_loss_weight: float = 0.0, symmetric_labels: tuple[int, ...] = (),
                 moving_head: nn.Module | None = None, moving_head_loss_weight: float = 0.0,
                 stereo_static_only: bool = False, oracle_moving: bool = False, stereo_isolated: bool = False,
                 isolated_mono_gradient: str = "all", query_reference_source: bool = False,
                 moving_threshold: float = 0.5, reference_dropout: float = 0.0):
        super().__init__()
        self.detach_matching, self.matching_loss_weight = detach_matching, matching_loss_weight
        self.stereo_depth_loss_weight, self.gate_loss_weight = stereo_depth_loss_weight, gate_loss_weight
        self.oracle_matching, self.oracle_prior_noise = oracle_matching, oracle_prior_noise
        self.backbone, self.detector2d, self.roi_features = backbone, detector2d, roi_features
        self.mono_generator, self.masm, self.rtsm, self.gate = mono_generator, masm, rtsm, gate
        self.decoder, self.head, self.loss = decoder, head, loss
        self.proposal_cfg, self.query, self.decoder_frames = proposal_cfg, query, decoder_frames
        self.decoder_prev_rois, self.max_boxes = decoder_prev_rois, max_boxes
        self.level = feature_name(feature_stride)
        self.coder = BoxCoder(point_cloud_range)
        dims = decoder.dims
        self.query_content = nn.Linear(dims, dims)
        self.track_velocity, self.motion_velocity = track_velocity, motion_velocity
        self.oracle_velocity_noise = oracle_velocity_noise
        # ours (model.roi_heading_loss_weight): the allocentric heading from the RoI features, resolving front / back
        self.roi_heading, self.roi_heading_loss_weight = roi_heading, roi_heading_loss_weight
        # ours (model.moving_head_loss_weight / stereo_static_only): which RoIs move, and no static-world sweep for them
        self.moving_head, self.moving_head_loss_weight = moving_head, moving_head_loss_weight
        self.stereo_static_only = stereo_static_only and moving_head is not None
        self.oracle_moving = oracle_moving and moving_head is not None
        self.moving_logit_threshold = math.log(moving_threshold / (1 - moving_threshold))  # sigmoid(l) <= t
        self.stereo_isolated = stereo_isolated  # ours: the branch trains on its own losses (see _sample)
        self.isolated_mono_gradient = isolated_mono_gradient
        self.reference_dropout = reference_dropout  # ours: training RoIs with history that keep the mono reference
        self.register_buffer("symmetric_labels", torch.tensor(symmetric_labels, dtype=torch.long), persistent=False)
        if track_velocity:  # ours: the query reads a tracker's velocity; zero at the start (the S-config's query)
            self.track_input = zero_output_mlp(6, dims)
        if query == "fixed":
            self.fixed_reference = nn.Parameter(torch.rand(num_fixed_queries, 3))
            self.fixed_content = nn.Parameter(torch.zeros(num_fixed_queries, dims))
            nn.init.normal_(self.fixed_content, std=0.02)
        self.uses_history = query in ("stereo", "mixed") or decoder_frames == "T"
        self.freeze_image_stage = freeze_image_stage  # ours: see ModelConfig.freeze_image_stage
        if freeze_image_stage:
            self.backbone.requires_grad_(False)
            self.backbone.eval()
        self.feature_cache = ByteBudgetLRU(feature_cache_mb, lambda f: sum(t.nbytes for t in f.values())) \
            if feature_cache_mb > 0 else None
        self.feature_store = feature_store  # ours (speed): a FeatureStore shared between runs, or None
        self.stored_features_at_eval = False  # ours (speed): evaluation reads / writes the store too (no FPS then)
        self.query_reference_source = query_reference_source
        if query_reference_source:  # ours: built on a forked RNG, so every other parameter starts as without it
            with torch.random.fork_rng(devices=[]):
                self.source_input = zero_output_mlp(2, dims)

    def train(self, mode: bool = True) -> "StereoMV2D":
        super().train(mode)
        if self.freeze_image_stage:
            self.backbone.eval()  # fixed BatchNorm statistics: the features are a function of the image alone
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
            if (not self.training and not self.stored_features_at_eval) or \
                    (self.feature_cache is None and self.feature_store is None):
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
                        self._keep_features(key, {name: level[b * N:(b + 1) * N].clone() for name, level in features.items()})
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
    def forward(self, batch: dict[str, Any], memory: list[FrameMemory | None] | None = None,
                compute_loss: bool | None = None) -> dict[str, Any]:
        """batch: ``smv2d.data.loader.collate`` output; memory: per sample the previous frame's memory
        (None at a scene start). Returns losses (when training), detections, the new memory and per-RoI
        diagnostics (p_mono, p_stereo, confidence)."""
        compute_loss = self.training if compute_loss is None else compute_loss
        cur = batch["current"]
        B, N = cur["images"].shape[:2]
        H, W = cur["images"].shape[-2:]
        features = self.image_features(cur)
        oracle = type(self.detector2d).__name__ == "OracleDetector"
        targets = [{"boxes": batch["boxes2d"][b][v], "labels": batch["labels2d"][b][v]} for b in range(B) for v in range(N)]
        if compute_loss or not self.detector2d.training:
            detections, losses = self.detector2d(features, (W, H), targets if (compute_loss or oracle) else None)
        else:  # e.g. the previous frame of pair mode: the detector's inference path, no loss
            self.detector2d.eval()
            detections, _ = self.detector2d(features, (W, H), targets if oracle else None)
            self.detector2d.train()
            losses = {}
        proposals = select_proposals(detections, targets if compute_loss else None, self.proposal_cfg)
        memory = memory or [None] * B
        outputs = {"detections": [], "memory": [], "aux": []}
        loss_3d = []
        for b in range(B):
            sample = self._sample(b, N, (W, H), features[self.level][b * N:(b + 1) * N], proposals[b * N:(b + 1) * N],
                                  cur, memory[b], batch["gt"][b] if compute_loss else None, batch["current"]["scene"][b],
                                  self._truth(batch, b), cur["images"][b])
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
        sub = {"current": {k: ([f[k] for f in frames] if not torch.is_tensor(frames[0][k]) else torch.stack([f[k] for f in frames]))
                           for k in frames[0] if k not in skip},
               "boxes2d": [f["boxes2d"] for f in frames], "labels2d": [f["labels2d"] for f in frames],
               "boxes2d_index": [f.get("boxes2d_index") for f in frames], "gt": [f.get("gt") for f in frames]}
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
        return {"boxes2d": batch["boxes2d"][b], "index2d": index, "instance": gt["instance"], "centers": gt["centers"],
                "velocities": gt.get("velocities"), "labels": gt.get("labels")}

    # -- one sample's 3D stage --------------------------------------------------------------
    def _sample(self, b, N, image_size, feats, proposals, cur, memory, gt, scene, truth=None, images=None) -> dict[str, Any]:
        boxes = torch.cat([p["boxes"] for p in proposals])
        views = torch.cat([torch.full((len(p["boxes"]),), v, dtype=torch.long, device=boxes.device)
                           for v, p in enumerate(proposals)])
        K, c2e = cur["intrinsics"][b], cur["cam_to_ego"][b]
        ego, timestamp = cur["ego_to_global"][b], float(cur["timestamp"][b])
        rois = self.roi_features(feats, boxes, views, K, c2e)  # eq. 1, 10-11
        M = boxes.shape[0]
        pixels = None
        if self.rtsm.pixels:  # ours: normalised image crops of the RoIs for the photometric cost
            crops = roi_align(images.float() / 255.0, torch.cat([views[:, None].to(boxes.dtype), boxes], dim=1),
                              output_size=self.rtsm.roi_size, spatial_scale=1.0, sampling_ratio=2, aligned=True)
            pixels = normalise_crops(crops) if M else crops
        # ours (model.stereo_isolated): the temporal-stereo branch reads the RoI features without gradient, so the
        # image stage trains from the detection losses alone, as with mono queries
        stereo_rois = {**rois, "features": rois["features"].detach()} if self.stereo_isolated else rois
        embeddings = self.masm.embed(stereo_rois["features"])  # O_t
        mono = self.mono_generator(rois["features"], rois["Keq"], rois["cam_to_ego"], boxes)
        p_mono = mono["p_mono"]
        has_memory = memory is not None and len(memory) > 0 and memory.scene == scene
        if truth is not None:
            gt_index, identity = roi_identities(boxes, views, truth["boxes2d"], truth["index2d"], truth["instance"])
        else:
            gt_index = identity = torch.full((M,), NO_IDENTITY, dtype=torch.long, device=boxes.device)
        aux: dict[str, torch.Tensor] = {"boxes": boxes, "views": views, "p_mono": p_mono.detach(),
                                        "gt_index": gt_index, "identity": identity}
        extra_losses: dict[str, torch.Tensor] = {}
        roi_heading = None
        if self.roi_heading is not None:  # ours: the heading the RoI's appearance shows
            roi_heading = self.roi_heading(rois["features"])
            aux["roi_heading"] = roi_heading.detach()
            labels = gt["labels"] if gt is not None else (truth or {}).get("labels")
            g = gt_index.clamp(min=0)
            if labels is not None:  # the RoIs of an object with a front and a back (diagnostics, the loss)
                directed = (gt_index >= 0) & ~torch.isin(labels.to(boxes.device)[g], self.symmetric_labels) \
                    if len(labels) else gt_index >= 0
                aux["heading_directed"] = directed
            if gt is not None:
                extra_losses["loss_roi_heading"] = self.roi_heading_loss_weight * heading_loss(
                    roi_heading, gt["yaws"].to(boxes)[g] if len(gt["yaws"]) else boxes.new_zeros(M),
                    gt["centers"].to(boxes)[g] if len(gt["centers"]) else boxes.new_zeros(M, 3), rois["cam_to_ego"], directed)
        p_stereo, confidence, A, E = p_mono, torch.zeros(M, device=boxes.device), None, None
        # the matched previous RoI of each RoI, for the tracker's velocity (ours: model.track_velocity)
        history = torch.zeros(M, dtype=torch.bool, device=boxes.device)
        matched_centre, previous_track = p_mono.new_zeros(M, 3), p_mono.new_zeros(M, 2)
        previous_known, dt = history.clone(), 1.0
        moving_logits = None
        if has_memory and self.uses_history and M > 0:
            E = memory.ego_motion(ego)
            dt = timestamp - memory.timestamp
            previous_ids = memory.identities if memory.identities is not None else \
                torch.full((len(memory),), NO_IDENTITY, dtype=torch.long, device=boxes.device)
            if self.oracle_matching:  # upper bound (ours): A_t from GT identities
                A, aligned = oracle_assignment(identity, previous_ids), self.masm.align(memory, E, dt)
            else:
                match = self.masm(embeddings, memory, E, dt, p_mono)  # eq. 2-8
                A, aligned = match["A"], match["aligned"]
                if self.matching_loss_weight > 0 and gt is not None:  # ours: supervised matching
                    targets, rows = matching_targets(identity, previous_ids)
                    extra_losses["loss_match"] = self.matching_loss_weight * matching_nll(A, targets, rows)
                if self.detach_matching:  # released code: no detection-loss gradient reaches the matching
                    A = A.detach()
            gt_depth = self._gt_depth(truth, gt_index, rois)
            oracle_depth = None
            if self.oracle_prior_noise >= 0:  # upper bound (ours): the eq. 12 prior from GT depth
                oracle_depth = gt_depth * (1 + self.oracle_prior_noise * torch.randn_like(gt_depth))
            shift = memory.motion_shift(dt) if self.masm.motion_compensation else None
            mono_depth = camera_depth(p_mono.detach(), rois["cam_to_ego"])
            photo = previous_photo = None
            if self.rtsm.zncc_image:  # ours: the ZNCC samples the full images
                photo = {"images": images.float() / 255.0, "intrinsics": K, "views": views}
                previous_photo = {"images": memory.images.float() / 255.0, "intrinsics": memory.intrinsics,
                                  "views": memory.views, "cam_to_ego": memory.cam_to_ego}
            mono_uv = mono["uv"].detach() if self.stereo_isolated else mono["uv"]
            stereo = self.rtsm(A, aligned, stereo_rois, memory.features, memory.Keq, memory.cam_to_ego, E, shift, mono_uv,
                               oracle_depth, pixels, memory.pixels, mono_depth, photo, previous_photo)  # eq. 9-15
            history = stereo["history"]
            # the matched previous centre moved into the current ego frame by the ego motion alone (eq. 3
            # without motion compensation): (centre_t - it) / dt is a tracker's velocity
            matched_centre = apply_transform(E, memory.centers[stereo["matched"]]).detach()
            if self.moving_head is not None:  # ours: the displacement from the matched previous centre is one cue
                displacement = displacement_velocity(p_mono, matched_centre, dt)
                evidence = None
                if self.moving_head.sweep:  # ours (model.moving_head_sweep): the static-world sweep's verdict
                    azimuth = ray_azimuth(p_mono.detach(), rois["cam_to_ego"])
                    motion = self.rtsm.motion_evidence(stereo["zncc"], stereo["hypotheses"], stereo["prior_depth"],
                                                       mono_depth.clamp(min=self.rtsm.min_depth), stereo["depth"])
                    evidence = torch.cat([motion, azimuth.sin()[:, None], azimuth.cos()[:, None]], dim=1)
                moving_logits = self._moving_logits(mono["embedding"], p_mono, displacement, stereo["real_match"], truth,
                                                    gt_index, rois["features"], evidence)
            if self.stereo_static_only:  # ours: the sweep reads a static world; the RoIs called moving keep mono
                history = history & (moving_logits <= self.moving_logit_threshold)
            if memory.track_velocities is not None:
                previous_track = memory.track_velocities[stereo["matched"]]
                previous_known = memory.track_known[stereo["matched"]] & history
            gate = self.gate(A, stereo_rois["features"], memory.features, embeddings, memory.embeddings, history,
                             stereo["sweep_statistics"], memory.velocities,
                             moving_logits.sigmoid() if moving_logits is not None else None,
                             view_context(p_mono.detach(), rois["cam_to_ego"], stereo["parallax"])
                             if self.gate.context else None)  # eq. 17-20
            p_stereo = torch.where(history[:, None], stereo["p_stereo"], p_mono)
            confidence = gate["confidence"]
            if self.stereo_depth_loss_weight > 0 and gt is not None:  # ours: direct depth supervision
                right = history & (identity >= 0) & (previous_ids[stereo["matched"]] == identity) & torch.isfinite(gt_depth)
                # select before the arithmetic: a NaN depth (no GT box) would give NaN gradients even masked
                d, target = stereo["soft_depth"][right], gt_depth[right]
                err = ((d - target).abs() / target.clamp(min=1.0)).mean() if right.any() else stereo["soft_depth"].sum() * 0.0
                extra_losses["loss_stereo_depth"] = self.stereo_depth_loss_weight * err
            if self.gate_loss_weight > 0 and gt is not None:  # ours: c learns whether stereo beats mono
                known = history & torch.isfinite(gt_depth)
                closer = ((stereo["depth"] - gt_depth).abs() < (mono_depth - gt_depth).abs()).to(confidence)
                bce = F.binary_cross_entropy(confidence[known].clamp(1e-4, 1 - 1e-4), closer[known].detach()) \
                    if known.any() else confidence.sum() * 0.0
                extra_losses["loss_gate"] = self.gate_loss_weight * bce
            aux.update(p_stereo=p_stereo.detach(), confidence=confidence.detach(), stereo_depth=stereo["depth"].detach(),
                       matched=stereo["matched"], A=A.detach(), history=history, prior_depth=stereo["prior_depth"].detach(),
                       p_prior=stereo["p_prior"].detach(), window=stereo["window"].detach(), parallax=stereo["parallax"],
                       matched_identity=previous_ids[stereo["matched"]],
                       matched_speed=memory.velocities[stereo["matched"]].detach().norm(dim=1),
                       matched_centre=matched_centre, dt=torch.full((M,), dt, device=boxes.device),
                       identity_in_memory=(identity >= 0) & (identity[:, None] == previous_ids[None, :]).any(dim=1))
        if self.moving_head is not None:
            if moving_logits is None:  # no memory: position and appearance only
                moving_logits = self._moving_logits(mono["embedding"], p_mono, p_mono.new_zeros(M, 2), history, truth,
                                                    gt_index, rois["features"])
            aux["moving_prob"] = moving_logits.sigmoid().detach()
            if gt is not None and not self.oracle_moving:
                extra_losses["loss_moving"] = self.moving_head_loss_weight * moving_loss(
                    moving_logits, gt["velocities"] if "velocities" in gt else p_mono.new_zeros(0, 2), gt_index)

        if self.query == "fixed":
            reference = self.fixed_reference.sigmoid()
            content = self.fixed_content
            pooled = rois["features"].mean(dim=(2, 3))
            keys = pooled[None] if M else pooled.new_zeros(1, 1, pooled.shape[1])
            key_pos = rois["pos"].mean(dim=(2, 3))[None] if M else keys.clone()
            key_mask = None
        else:
            if self.query == "mono":
                p_ref = p_mono
            elif self.query == "stereo":
                p_ref = p_stereo
            else:
                c_ref = confidence
                if self.training and self.reference_dropout > 0:  # ours: the decoder also learns to correct the
                    # mono prior on RoIs the sweep serves (a mixed-trained decoder corrects it less than a mono one)
                    c_ref = torch.where(torch.rand_like(confidence) < self.reference_dropout, 0.0, confidence)
                p_ref = fuse(p_stereo, p_mono, c_ref)  # eq. 16
                if self.stereo_isolated:  # ours: the detection loss moves the mono prior as with mono queries,
                    straight_through = p_mono - p_mono.detach()  # not c or the sweep (their own losses do)
                    if self.isolated_mono_gradient == "mono_rois":  # only where the reference is the mono prior
                        straight_through = straight_through * (~history)[:, None].to(p_mono)
                    p_ref = p_ref.detach() + straight_through
            aux["p_ref"] = p_ref.detach()
            reference = self.coder.normalize_points(p_ref).clamp(0.0, 1.0)
            # the query content comes from the mono generator's RoI embedding, not from MASM's O_t: training
            # the matching must not move the queries (the paper does not tie the two)
            content = self.query_content(mono["embedding"])
            if self.track_velocity:  # ours: what a tracker knows of the RoI's motion (m/s / 10; 0 without history)
                moved = displacement_velocity(p_ref.detach(), matched_centre, dt)
                cue = torch.cat([moved / 10.0, previous_track / 10.0, previous_known[:, None].to(moved),
                                 history[:, None].to(moved)], dim=1) * history[:, None].to(moved)
                content = content + self.track_input(cue)
            if self.query_reference_source:  # ours: the decoder knows whether its reference is the sweep's or mono's
                used = history[:, None].to(content)
                content = content + self.source_input(torch.cat([used, confidence.detach()[:, None] * used], dim=1))
            keys, key_pos, key_mask = self._keys(rois, K, c2e, image_size, memory if has_memory else None, A, E), None, None
        aux["reference"] = reference.detach()

        if reference.shape[0] == 0:
            layers = torch.zeros(self.decoder_layers, 0, self.decoder.dims, device=boxes.device)
        else:
            layers = self.decoder(content, reference, keys, key_pos, key_mask)
        out = self.head(layers, reference)
        result: dict[str, Any] = {"aux": aux}
        if gt is not None:
            result["losses"] = self.loss(out.cls_logits, out.boxes, gt, flip_logits=out.flip_logits)
            for name in ("loss_match", "loss_stereo_depth", "loss_gate", "loss_roi_heading", "loss_moving"):  # ours (0 when off / no history)
                if name in extra_losses or self._uses_loss(name):
                    value = extra_losses.get(name, out.boxes.sum() * 0.0)
                    result["losses"][name] = value
                    result["losses"]["loss_3d"] = result["losses"]["loss_3d"] + value
        final = apply_heading_flip(out.boxes[-1].detach(), None if out.flip_logits is None else out.flip_logits[-1].detach())
        if roi_heading is not None and self.query != "fixed":  # one query per RoI
            final = resolve_direction(final, roi_heading.detach(), rois["cam_to_ego"])
        result["detections"] = postprocess(out.cls_logits[-1].detach(), final, self.max_boxes)
        decoded = BoxCoder.to_boxes(final)
        centres = decoded["centers"] if self.query != "fixed" else p_mono.detach()
        velocities = decoded["velocities"] if self.query != "fixed" else p_mono.new_zeros(M, 2)
        if self.query != "fixed":
            aux.update(centre=centres, velocity=velocities)
        track, known = track_velocity(centres, matched_centre, previous_track, previous_known, history, dt) \
            if self.track_velocity or self.motion_velocity == "track" else (None, None)
        motion = self._motion_velocities(velocities, track, known, truth, gt_index)
        result["memory"] = FrameMemory(centres, velocities, embeddings.detach(), rois["features"].detach(),
                                       rois["Keq"].detach(), rois["cam_to_ego"].detach(), boxes.detach(), views,
                                       image_size, ego.detach(), timestamp, scene, identity, pixels,
                                       images if self.rtsm.zncc_image else None, K if self.rtsm.zncc_image else None,
                                       track, known, motion)
        return result

    def _motion_velocities(self, velocities, track, known, truth, gt_index) -> torch.Tensor | None:
        """Ours (``model.motion_velocity``): the velocities the next frame's motion compensation follows, None =
        the decoded ones. `track`: the tracker's where the RoI had history; `oracle`: the GT object's."""
        if self.motion_velocity == "track" and track is not None:
            return torch.where(known[:, None], track, velocities).detach()
        if self.motion_velocity == "oracle" and truth is not None and truth.get("velocities") is not None \
                and (gt_index >= 0).any():
            gt_v = truth["velocities"].to(velocities)[gt_index.clamp(min=0), :2]
            gt_v = gt_v + self.oracle_velocity_noise * torch.randn_like(gt_v)
            usable = (gt_index >= 0)[:, None] & torch.isfinite(gt_v)
            return torch.where(usable, gt_v, velocities).detach()
        return None

    def _uses_loss(self, name: str) -> bool:
        weight = {"loss_match": self.matching_loss_weight, "loss_stereo_depth": self.stereo_depth_loss_weight,
                  "loss_gate": self.gate_loss_weight, "loss_roi_heading": self.roi_heading_loss_weight,
                  "loss_moving": self.moving_head_loss_weight}[name]
        if name in ("loss_roi_heading", "loss_moving"):
            return weight > 0
        return weight > 0 and self.uses_history and not (name == "loss_match" and self.oracle_matching)

    def _moving_logits(self, embedding, p_mono, displacement, matched, truth, gt_index, roi_features,
                       evidence=None) -> torch.Tensor:
        """(M,) logits of the moving head (ours) from the mono embedding, the mono position, the displacement from
        the matched previous centre (m/s; 0 where ``matched`` is false) and, with ``moving_head_sweep``, the sweep's
        ``evidence``; with ``oracle_moving`` +-10 from the GT object's motion where the RoI has one."""
        logits = self.moving_head(embedding, p_mono, displacement, matched, roi_features, evidence)
        if self.oracle_moving and truth is not None and truth.get("velocities") is not None:
            target, known = moving_targets(truth["velocities"].to(logits), gt_index)
            logits = torch.where(known, 20.0 * target - 10.0, logits.detach())
        return logits

    @staticmethod
    def _gt_depth(truth, gt_index: torch.Tensor, rois: dict[str, torch.Tensor]) -> torch.Tensor:
        """(M,) camera depth of each RoI's GT object centre in its own view; NaN without a GT box."""
        depth = torch.full(gt_index.shape, float("nan"), device=gt_index.device)
        if truth is None or not (gt_index >= 0).any():
            return depth
        centres = truth["centers"].to(depth)[gt_index.clamp(min=0)]
        return torch.where(gt_index >= 0, camera_depth(centres, rois["cam_to_ego"]), depth)

    @property
    def decoder_layers(self) -> int:
        return len(self.decoder.layers)

    def _keys(self, rois, K, c2e, image_size, memory, A, E):
        """Per query: its own RoI's tokens and those of its correlated RoIs (one per other view);
        T-config: also its top matched previous RoIs (their PE recomputed in the current ego frame)."""
        feats, pos = rois["features"], rois["pos"]
        M, C, r, _ = feats.shape
        corr = correlated_rois(rois["boxes"], rois["views"], rois["Keq"], rois["cam_to_ego"], K, c2e, image_size, r)
        corr[torch.arange(M), rois["views"]] = torch.arange(M, device=corr.device)  # own RoI in its own view
        tok = feats.flatten(2).transpose(1, 2)  # (M, r*r, C)
        tok_pos = pos.flatten(2).transpose(1, 2)
        index, mask = corr.clamp(min=0), corr < 0
        if self.decoder_frames == "T" and memory is not None and A is not None:
            k = min(self.decoder_prev_rois, len(memory))
            weight, idx = A[:, :-1].topk(k, dim=1)
            prev_tok = memory.features.flatten(2).transpose(1, 2)
            prev_pos = self.roi_features.position_embedding(memory.Keq, E @ memory.cam_to_ego).flatten(2).transpose(1, 2)
            tok, tok_pos = torch.cat([tok, prev_tok]), torch.cat([tok_pos, prev_pos])
            index, mask = torch.cat([index, M + idx], dim=1), torch.cat([mask, weight < 1e-3], dim=1)
        return KeySet(tok, tok_pos, index, mask)
