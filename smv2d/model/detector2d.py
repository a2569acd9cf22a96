"""The 2D detector on the shared FPN features (paper Fig. 2; Table VIII's `model.detector`), and the
proposal post-processing that turns its detections into the 3D stage's RoIs.

Three implementations behind one interface, built by ``build_detector2d``:

    detections, losses = detector(features, image_size, targets)

- ``features``: OrderedDict name -> (N_views, C, h, w), the ``ImageBackbone`` levels ('p3' = stride 8 ...);
- ``image_size``: (W, H) of the network input;
- ``targets``: per view dict(boxes=(K, 4) float x1y1x2y2 pixels, labels=(K,) int64 in 0..num_classes-1),
  given in training (losses are computed), None at inference;
- ``detections``: per view dict(boxes (D, 4), scores (D,), labels (D,) in 0..num_classes-1), detached,
  produced in training too (MV2D feeds the detector's test-time output to the 3D stage during training);
- ``losses``: dict of scalar terms named ``loss_*2d``; the 2D loss of eq. 21 is their plain sum.
"""

from __future__ import annotations

import warnings
from collections import OrderedDict

import torch
from torch import Tensor, nn
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.roi_heads import RoIHeads
from torchvision.models.detection.rpn import RegionProposalNetwork, RPNHead
from torchvision.ops import MultiScaleRoIAlign, batched_nms, box_iou, clip_boxes_to_image, nms

from smv2d.errors import ConfigError, DataError
from smv2d.model.backbone import POOLED_STRIDE, feature_name

Detections = list[dict[str, Tensor]]


def _clean_targets(targets: list[dict[str, Tensor]]) -> list[dict[str, Tensor]]:
    """Drop degenerate GT boxes (zero width or height), which would give infinite regression targets."""
    out = []
    for t in targets:
        b = t["boxes"].float()
        keep = (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
        out.append({"boxes": b[keep], "labels": t["labels"][keep].long()})
    return out


DETECTOR_LEVELS = (8, 16, 32)
"""The FPN levels (image strides) YOLOX reads (its design); Faster R-CNN reads ``model.detector_strides``."""


class FasterRCNNDetector(nn.Module):
    """torchvision's RPN + RoI heads wired on our FPN levels (no second backbone).

    The RPN reads every level of ``strides`` (the paper's: 4-64, five levels), the box head's RoIAlign those up to
    stride 32 (mmdetection's RoI extractor, ``featmap_strides=[4, 8, 16, 32]``; torchvision's leaves out its
    ``pool`` level likewise). Anchors: sizes ``anchor_scales`` x s ((8s,) is mmdetection's; the CPU presets' (s, 2s,
    4s) fit their small images) x ratios (0.5, 1, 2) at each level of stride s. ``rpn_pre_nms_top_n`` is per level
    (torchvision's semantics) and defaults to ``rpn_post_nms_top_n``, as mmdet's RPN (nms_pre = max_per_img = 1000)."""

    reads_ground_truth = False

    def __init__(
        self,
        in_channels: int,
        num_classes: int,
        strides: tuple[int, ...] = (4, 8, 16, 32, POOLED_STRIDE),
        rpn_pre_nms_top_n: int | None = None,
        rpn_post_nms_top_n: int = 1000,
        box_batch_size_per_image: int = 512,
        box_head_dims: int = 1024,
        box_score_thresh: float = 0.05,
        box_nms_thresh: float = 0.5,
        box_detections_per_img: int = 100,
        roi_output_size: int = 7,
        anchor_scales: tuple[int, ...] = (8,),
    ):
        super().__init__()
        self.num_classes = num_classes
        strides = tuple(sorted(strides))
        self.featmap_names = [feature_name(s) for s in strides]
        anchors = AnchorGenerator(
            tuple(tuple(k * s for k in anchor_scales) for s in strides), ((0.5, 1.0, 2.0),) * len(strides)
        )
        pre = rpn_pre_nms_top_n or rpn_post_nms_top_n
        self.rpn = RegionProposalNetwork(
            anchors,
            RPNHead(in_channels, anchors.num_anchors_per_location()[0]),
            fg_iou_thresh=0.7,
            bg_iou_thresh=0.3,
            batch_size_per_image=256,
            positive_fraction=0.5,
            pre_nms_top_n=dict(training=pre, testing=pre),
            post_nms_top_n=dict(training=rpn_post_nms_top_n, testing=rpn_post_nms_top_n),
            nms_thresh=0.7,
        )
        self.roi_heads = RoIHeads(
            MultiScaleRoIAlign(
                [feature_name(s) for s in strides if s < POOLED_STRIDE], roi_output_size, sampling_ratio=2
            ),
            TwoMLPHead(in_channels * roi_output_size**2, box_head_dims),
            FastRCNNPredictor(box_head_dims, num_classes + 1),  # + background (index 0)
            fg_iou_thresh=0.5,
            bg_iou_thresh=0.5,
            batch_size_per_image=box_batch_size_per_image,
            positive_fraction=0.25,
            bbox_reg_weights=None,
            score_thresh=box_score_thresh,
            nms_thresh=box_nms_thresh,
            detections_per_img=box_detections_per_img,
        )

    def forward(self, features, image_size: tuple[int, int], targets: list[dict[str, Tensor]] | None = None):
        feats = OrderedDict((k, features[k]) for k in self.featmap_names)  # the RPN uses every level it gets
        n, (w, h) = next(iter(feats.values())).shape[0], image_size
        # The anchor generator reads only the batch's (H, W) from ImageList.tensors: an expanded view is free.
        images = ImageList(feats[self.featmap_names[0]].new_zeros(1, 1, 1, 1).expand(n, 3, h, w), [(h, w)] * n)
        tv_targets = None
        if targets is not None:  # torchvision's labels are 1..num_classes, 0 = background
            tv_targets = [{"boxes": t["boxes"], "labels": t["labels"] + 1} for t in _clean_targets(targets)]
        proposals, rpn_losses = self.rpn(images, feats, tv_targets)
        dets, roi_losses = self.roi_heads(feats, proposals, images.image_sizes, tv_targets)
        if self.training:  # RoIHeads yields no detections in training: run its test path on the same proposals
            with torch.no_grad():
                rh = self.roi_heads
                x = rh.box_head(rh.box_roi_pool(feats, proposals, images.image_sizes))
                boxes, scores, labels = rh.postprocess_detections(*rh.box_predictor(x), proposals, images.image_sizes)
                dets = [dict(boxes=b, scores=s, labels=l) for b, s, l in zip(boxes, scores, labels)]
        detections = [
            dict(boxes=d["boxes"].detach(), scores=d["scores"].detach(), labels=d["labels"] - 1) for d in dets
        ]
        losses = {}
        if targets is not None:
            losses = {
                "loss_cls2d": roi_losses["loss_classifier"],
                "loss_reg2d": roi_losses["loss_box_reg"],
                "loss_rpn_cls2d": rpn_losses["loss_objectness"],
                "loss_rpn_reg2d": rpn_losses["loss_rpn_box_reg"],
            }
        return detections, losses


class YOLOXDetector(nn.Module):
    """The YOLOX decoupled head (``yolox.models.YoloxHead``, pixeltable-yolox) on FPN strides 8/16/32,
    trained with its SimOTA assignment and losses (IoU x5, objectness BCE, class BCE).

    The head's own ``forward`` returns either losses or decoded outputs; we run its layers once and call
    its ``get_output_and_grid`` / ``get_losses`` so that training yields both. Its hidden width is the
    FPN width (``width = C / 256``). The extra L1 loss YOLOX switches on for its last 15 epochs is off."""

    reads_ground_truth = False

    strides = DETECTOR_LEVELS

    def __init__(
        self,
        in_channels: int,
        num_classes: int,
        score_thresh: float = 0.05,
        nms_thresh: float = 0.65,
        detections_per_img: int = 100,
        pre_nms_top_n: int = 1000,
    ):
        super().__init__()
        from yolox.models.yolo_head import YoloxHead  # imported here: pulls in cv2 and loguru

        self.num_classes = num_classes
        self.featmap_names = [feature_name(s) for s in self.strides]
        self.head = YoloxHead(
            num_classes,
            width=in_channels / 256,
            strides=list(self.strides),
            in_channels=[256] * len(self.strides),
            act="silu",
        )
        for m in self.head.modules():  # YOLOX's own initialisation (yolox.config: init_yolo + initialize_biases)
            if isinstance(m, nn.BatchNorm2d):
                m.eps, m.momentum = 1e-3, 0.03
        self.head.initialize_biases(1e-2)
        self.score_thresh, self.nms_thresh = score_thresh, nms_thresh
        self.detections_per_img, self.pre_nms_top_n = detections_per_img, pre_nms_top_n

    def forward(self, features, image_size: tuple[int, int], targets: list[dict[str, Tensor]] | None = None):
        hd = self.head
        hd.grids = [torch.zeros(1)] * len(self.strides)  # the head caches grids by shape only, not device / dtype
        outputs, x_shifts, y_shifts, strides = [], [], [], []
        for k, (name, stride) in enumerate(zip(self.featmap_names, self.strides)):
            x = hd.stems[k](features[name])
            reg_feat = hd.reg_convs[k](x)
            cls = hd.cls_preds[k](hd.cls_convs[k](x))
            raw = torch.cat([hd.reg_preds[k](reg_feat), hd.obj_preds[k](reg_feat), cls], 1)
            out, grid = hd.get_output_and_grid(raw, k, stride, raw.type())  # (N, h*w, 5 + C): cxcywh px, logits
            outputs.append(out)
            x_shifts.append(grid[:, :, 0])
            y_shifts.append(grid[:, :, 1])
            strides.append(torch.full((1, grid.shape[1]), float(stride), dtype=raw.dtype, device=raw.device))
        outputs = torch.cat(outputs, 1)
        losses = {}
        if targets is not None:
            with warnings.catch_warnings():  # the head's assignment calls the deprecated torch.cuda.amp.autocast
                warnings.filterwarnings("ignore", message=".*torch.cuda.amp.autocast", category=FutureWarning)
                labels = self._labels(targets, outputs)
                _, iou, obj, cls, _, _ = hd.get_losses(
                    None, x_shifts, y_shifts, strides, labels, outputs, [], dtype=outputs.dtype
                )
            losses = {"loss_cls2d": cls, "loss_reg2d": iou, "loss_obj2d": obj}
        return self._postprocess(outputs.detach(), image_size), losses

    def _labels(self, targets, outputs: Tensor) -> Tensor:
        """YOLOX's label tensor (N, max_gt, 5) of [class, cx, cy, w, h], zero rows as padding."""
        targets = _clean_targets(targets)
        labels = outputs.new_zeros(len(targets), max([1] + [len(t["boxes"]) for t in targets]), 5)
        for i, t in enumerate(targets):
            b = t["boxes"]
            cxcywh = torch.cat([(b[:, :2] + b[:, 2:]) / 2, b[:, 2:] - b[:, :2]], 1)
            labels[i, : len(b)] = torch.cat([t["labels"][:, None].to(b), cxcywh], 1)
        return labels

    def _postprocess(self, outputs: Tensor, image_size: tuple[int, int]) -> Detections:
        w, h = image_size
        cxcy, wh = outputs[..., :2], outputs[..., 2:4]
        boxes = clip_boxes_to_image(torch.cat([cxcy - wh / 2, cxcy + wh / 2], -1), (h, w))
        scores, labels = (outputs[..., 5:].sigmoid() * outputs[..., 4:5].sigmoid()).max(-1)
        detections = []
        for b, s, l in zip(boxes, scores, labels):
            keep = (s >= self.score_thresh).nonzero().squeeze(1)
            keep = keep[s[keep].argsort(descending=True)[: self.pre_nms_top_n]]
            keep = keep[batched_nms(b[keep], s[keep], l[keep], self.nms_thresh)[: self.detections_per_img]]
            detections.append(dict(boxes=b[keep], scores=s[keep], labels=l[keep]))
        return detections


class OracleDetector(nn.Module):
    """Projected GT 2D boxes as detections, for 3D-only studies (also at inference: it is an oracle).

    Each box is kept with probability 1 - ``drop``; its corners move by N(0, ``jitter`` x box width)
    horizontally and N(0, ``jitter`` x box height) vertically; score 1.0. The noise comes from a
    ``torch.Generator`` seeded at every call with ``seed`` (the caller passes e.g. the sample index for
    reproducible evaluations) or, when omitted, with ``self.seed + number of previous calls``."""

    reads_ground_truth = True
    """The GT 2D boxes are its input at inference too (the model passes them)."""

    def __init__(self, num_classes: int, jitter: float = 0.05, drop: float = 0.05, seed: int = 0):
        super().__init__()
        self.num_classes, self.jitter, self.drop, self.seed = num_classes, jitter, drop, seed
        # a buffer, so that the jitter stream is saved in checkpoints and resumes exactly
        self.register_buffer("calls", torch.zeros((), dtype=torch.long))

    def forward(
        self,
        features,
        image_size: tuple[int, int],
        targets: list[dict[str, Tensor]] | None = None,
        seed: int | None = None,
    ):
        if targets is None:
            raise DataError(
                "the oracle 2D detector (model.detector = oracle) needs the GT 2D boxes of every view, "
                "also at inference; pass them as targets"
            )
        g = torch.Generator().manual_seed(self.seed + int(self.calls) if seed is None else seed)
        self.calls += 1
        w, h = image_size
        detections = []
        for t in _clean_targets(targets):
            b = t["boxes"].detach().cpu()
            keep = torch.rand(len(b), generator=g) >= self.drop
            size = (b[:, 2:] - b[:, :2]).repeat(1, 2)
            b = clip_boxes_to_image(b + torch.randn(b.shape, generator=g) * self.jitter * size, (h, w))
            b, labels = b[keep].to(t["boxes"].device), t["labels"][keep.to(t["labels"].device)]
            detections.append(dict(boxes=b, scores=torch.ones(len(b), device=b.device), labels=labels))
        return detections, {}


def detector_strides(cfg, detector: str | None = None) -> tuple[int, ...]:
    """The FPN levels (image strides) the 2D detector ``detector`` (default ``cfg.detector``) of a ``ModelConfig``
    reads: ``cfg.detector_strides`` for Faster R-CNN, 8-32 for YOLOX, none for the oracle."""
    detector = detector or cfg.detector
    return {"faster_rcnn": tuple(cfg.detector_strides), "yolox": YOLOXDetector.strides}.get(detector, ())


def build_detector2d(cfg, num_classes: int, image_size: tuple[int, int]) -> nn.Module:
    """The 2D detector named by ``cfg.detector`` (a ``ModelConfig``), reading ``cfg.fpn_channels``-wide
    FPN levels named as ``smv2d.model.backbone`` does. ``image_size`` (W, H) is kept as ``.image_size``."""
    keep_thr = cfg.proposal_score_thr  # emit everything select_proposals could keep
    per_img = max(100, 2 * cfg.max_proposals_per_view)
    if cfg.detector == "faster_rcnn":
        det = FasterRCNNDetector(
            cfg.fpn_channels,
            num_classes,
            strides=tuple(cfg.detector_strides),
            rpn_post_nms_top_n=cfg.rpn_post_nms_top_n,
            box_batch_size_per_image=cfg.box_batch_size_per_image,
            box_head_dims=cfg.box_head_dims,
            box_score_thresh=keep_thr,
            box_detections_per_img=per_img,
            anchor_scales=tuple(cfg.rpn_anchor_scales),
        )
    elif cfg.detector == "yolox":
        det = YOLOXDetector(cfg.fpn_channels, num_classes, score_thresh=keep_thr, detections_per_img=per_img)
    elif cfg.detector == "oracle":
        det = OracleDetector(num_classes, cfg.oracle_jitter, cfg.oracle_drop)
    else:
        raise ConfigError(f"model.detector {cfg.detector!r} is unknown; valid: faster_rcnn, yolox, oracle")
    det.image_size = tuple(image_size)
    return det


def select_proposals(detections: Detections, targets: list[dict[str, Tensor]] | None, cfg) -> Detections:
    """The proposal rules (docs/reference.md#released-config-values), per view: score >= ``proposal_score_thr``,
    both sides >= ``min_proposal_size`` px, class-agnostic NMS at ``proposal_nms_iou``, the ``max_proposals_per_view``
    best; then, in training (``targets`` given), every GT box whose best IoU with the kept detections is
    below ``gt_complement_iou`` is appended (score 1, its GT label; GT boxes under the min size are not,
    as in MV2D). Returns per view dict(boxes, scores, labels, is_gt) with ``is_gt`` marking GT complements;
    everything is detached (the 3D stage does not backprop into the 2D boxes)."""
    out = []
    for i, det in enumerate(detections):
        boxes, scores, labels = det["boxes"].detach(), det["scores"].detach(), det["labels"]
        side = (boxes[:, 2:] - boxes[:, :2]).min(1).values
        keep = ((scores >= cfg.proposal_score_thr) & (side >= cfg.min_proposal_size)).nonzero().squeeze(1)
        keep = keep[nms(boxes[keep], scores[keep], cfg.proposal_nms_iou)[: cfg.max_proposals_per_view]]
        boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
        is_gt = torch.zeros(len(boxes), dtype=torch.bool, device=boxes.device)
        if targets is not None:
            gt, gt_labels = targets[i]["boxes"].detach().to(boxes), targets[i]["labels"].to(labels)
            best = box_iou(gt, boxes).max(1).values if len(boxes) else gt.new_zeros(len(gt))
            add = (best < cfg.gt_complement_iou) & ((gt[:, 2:] - gt[:, :2]).min(1).values >= cfg.min_proposal_size)
            boxes, scores = torch.cat([boxes, gt[add]]), torch.cat([scores, scores.new_ones(int(add.sum()))])
            labels, is_gt = torch.cat([labels, gt_labels[add]]), torch.cat([is_gt, add.new_ones(int(add.sum()))])
        out.append(dict(boxes=boxes, scores=scores, labels=labels, is_gt=is_gt))
    return out
