"""3D detection head, box code, Hungarian assignment, losses (paper eq. 21) and NMS-free decoding.

Conventions (docs/reference.md#released-config-values; MV2D's CrossAttentionBoxHead / NMSFreeCoder):

- Box code, 10 dims: (cx, cy, log w, log l, cz, log h, sin yaw, cos yaw, vx, vy). Centres are in
  metres in the ego frame, sizes are (w, l, h) as in ``smv2d.data.sample``, velocities m/s.
- Reference points are normalised to [0, 1] in the point cloud range. The regression branch
  predicts centre *offsets in logit space*: centre = denorm(sigmoid(reg[[0, 1, 4]] + logit(ref))).
- "Decoded box code" = the regression output with dims 0, 1, 4 replaced by those centres in
  metres; the other dims are the raw regression. The Hungarian L1 cost and the L1 loss compare
  this decoded code with ``BoxCoder.encode(gt)``: centres in metres (not normalised), log sizes,
  sin/cos, velocities, exactly as the released code (``normalize_bbox`` leaves centres in metres).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import nn
from torchvision.ops import sigmoid_focal_loss

from smv2d.data.sample import Detections

CODE_SIZE = 10
CENTER_DIMS = (0, 1, 4)  # cx, cy, cz inside the box code
DEFAULT_PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
DEFAULT_CODE_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.5, 1.5, 2.0, 2.0)


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """logit(x) with x clamped to [0, 1] and both terms to >= eps (mmdet's inverse_sigmoid)."""
    x = x.clamp(0.0, 1.0)
    return torch.log(x.clamp(min=eps) / (1.0 - x).clamp(min=eps))


class BoxCoder:
    """The released box code (cx, cy, log w, log l, cz, log h, sin, cos, vx, vy) and reference points."""

    def __init__(self, point_cloud_range: Sequence[float] = DEFAULT_PC_RANGE, min_size: float = 1e-3):
        self.point_cloud_range = tuple(float(v) for v in point_cloud_range)
        self.min_size = min_size  # log() guard for degenerate sizes

    def _lo_span(self, like: torch.Tensor):
        pcr = torch.tensor(self.point_cloud_range, dtype=like.dtype, device=like.device)
        return pcr[:3], pcr[3:] - pcr[:3]

    def normalize_points(self, points: torch.Tensor) -> torch.Tensor:
        """Ego-frame metres (..., 3) -> [0, 1] in the point cloud range."""
        lo, span = self._lo_span(points)
        return (points - lo) / span

    def denormalize_points(self, points: torch.Tensor) -> torch.Tensor:
        """[0, 1] in the point cloud range (..., 3) -> ego-frame metres."""
        lo, span = self._lo_span(points)
        return points * span + lo

    def encode(
        self, centers: torch.Tensor, sizes: torch.Tensor, yaws: torch.Tensor, velocities: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Ego-frame boxes (K,3) centres, (K,3) sizes (w, l, h), (K,) yaws, (K,2) velocities -> (K, 10) targets."""
        if velocities is None:
            velocities = centers.new_zeros(*centers.shape[:-1], 2)
        log_wlh = sizes.clamp(min=self.min_size).log()
        return torch.cat(
            [
                centers[..., 0:2],
                log_wlh[..., 0:2],
                centers[..., 2:3],
                log_wlh[..., 2:3],
                yaws.sin().unsqueeze(-1),
                yaws.cos().unsqueeze(-1),
                velocities[..., 0:2],
            ],
            dim=-1,
        )

    def encode_gt(self, gt: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """``encode`` of a loader GT dict (all rows; filter by ``valid`` yourself)."""
        return self.encode(gt["centers"], gt["sizes"], gt["yaws"], gt.get("velocities"))

    def decode(self, reg: torch.Tensor, reference_points: torch.Tensor) -> torch.Tensor:
        """Raw regression (..., Q, 10) + normalised reference points (..., Q, 3) -> decoded code, centres in metres.

        PETR / StreamPETR / MV2D: centre = sigmoid(offset + inverse_sigmoid(ref)), then de-normalised.
        """
        xyz = (reg[..., list(CENTER_DIMS)] + inverse_sigmoid(reference_points)).sigmoid()
        xyz = self.denormalize_points(xyz)
        return torch.cat([xyz[..., 0:2], reg[..., 2:4], xyz[..., 2:3], reg[..., 5:]], dim=-1)

    @staticmethod
    def to_boxes(code: torch.Tensor) -> dict[str, torch.Tensor]:
        """Decoded code (..., 10) -> centres (m), sizes (w, l, h) (m), yaws (atan2(sin, cos)), velocities."""
        return {
            "centers": code[..., [0, 1, 4]],
            "sizes": code[..., [2, 3, 5]].exp(),
            "yaws": torch.atan2(code[..., 6], code[..., 7]),
            "velocities": code[..., 8:10],
        }


def _mlp(embed_dims: int, out_dims: int, num_fcs: int, layer_norm: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for _ in range(num_fcs):  # MV2D: (Linear, [LayerNorm], ReLU) x num_reg_fcs, then the output Linear
        layers += [nn.Linear(embed_dims, embed_dims)] + ([nn.LayerNorm(embed_dims)] if layer_norm else []) + [nn.ReLU()]
    return nn.Sequential(*layers, nn.Linear(embed_dims, out_dims))


class HeadOutput(NamedTuple):
    cls_logits: torch.Tensor  # (L, ..., Q, num_classes)
    boxes: torch.Tensor  # (L, ..., Q, 10) decoded code, centres in metres
    reg: torch.Tensor  # (L, ..., Q, 10) raw regression (centre dims are logit-space offsets)
    flip_logits: torch.Tensor | None = (
        None  # (L, ..., Q) "the regressed heading is backwards" (ours: model.heading_flip)
    )


class DetectionHead(nn.Module):
    """Per decoder layer a classification MLP (-> num_classes logits) and a regression MLP (-> 10).

    ``share_layers=False`` (default) gives every layer its own branches, as MV2D's CrossAttentionBoxHead
    (deep copies); ``True`` uses one pair for all layers (PETR/DETR3D without box refinement).
    """

    def __init__(
        self,
        embed_dims: int,
        num_classes: int,
        num_layers: int,
        point_cloud_range: Sequence[float] = DEFAULT_PC_RANGE,
        num_fcs: int = 2,
        share_layers: bool = False,
        prior_prob: float = 0.01,
        heading_flip: bool = False,
        allocentric_yaw: bool = False,
    ):
        super().__init__()
        self.num_classes, self.num_layers, self.share_layers = num_classes, num_layers, share_layers
        self.allocentric_yaw = allocentric_yaw
        self.coder = BoxCoder(point_cloud_range)
        n = 1 if share_layers else num_layers
        self.cls_branches = nn.ModuleList(_mlp(embed_dims, num_classes, num_fcs, layer_norm=True) for _ in range(n))
        self.reg_branches = nn.ModuleList(_mlp(embed_dims, CODE_SIZE, num_fcs, layer_norm=False) for _ in range(n))
        bias = -math.log((1.0 - prior_prob) / prior_prob)  # focal-loss prior (mmcv bias_init_with_prob)
        for branch in self.cls_branches:
            nn.init.constant_(branch[-1].bias, bias)
        # ours (model.heading_flip): a direction classifier beside the sin / cos regression, as the field's
        # camera detectors resolve the front / back ambiguity (FCOS3D / PGD's dir_cls, SECOND's direction bins)
        self.flip_branches = (
            nn.ModuleList(_mlp(embed_dims, 1, num_fcs, layer_norm=True) for _ in range(n)) if heading_flip else None
        )

    def forward(self, layer_outputs: torch.Tensor, reference_points: torch.Tensor) -> HeadOutput:
        """layer_outputs (L, ..., Q, C), reference_points (..., Q, 3) in [0, 1] -> HeadOutput stacked over L."""
        L = layer_outputs.shape[0]
        if L != self.num_layers:
            raise ValueError(f"got {L} decoder layer outputs, the head was built for {self.num_layers}")
        cls, reg, flip = [], [], []
        for i in range(L):
            b = 0 if self.share_layers else i
            cls.append(self.cls_branches[b](layer_outputs[i]))
            reg.append(self.reg_branches[b](layer_outputs[i]))
            if self.flip_branches is not None:
                flip.append(self.flip_branches[b](layer_outputs[i]).squeeze(-1))
        reg_t = torch.stack(reg)
        # Every layer adds the same initial reference point (docs/reference.md#released-config-values: no iterative
        # refinement).
        boxes = self.coder.decode(reg_t, reference_points)
        if self.allocentric_yaw:
            boxes = allocentric_to_ego_yaw(boxes)
        return HeadOutput(torch.stack(cls), boxes, reg_t, torch.stack(flip) if flip else None)


def allocentric_to_ego_yaw(boxes: torch.Tensor) -> torch.Tensor:
    """Ours (``model.allocentric_yaw``): decoded code (..., 10) whose (sin, cos) are read as the heading relative to
    the ray from the ego origin to the box centre (the allocentric angle alpha of SMOKE / FCOS3D / MonoFlex: what
    the object's appearance shows; the cameras sit within 1.6 m of the origin) -> the ego-frame heading
    yaw = alpha + atan2(y, x), the ray's azimuth detached. A rotation: the L1 and the matching see the same code."""
    phi = torch.atan2(boxes[..., 1], boxes[..., 0]).detach()
    return torch.cat([boxes[..., :6], rotate_heading(boxes[..., 6:8], phi), boxes[..., 8:]], dim=-1)


def rotate_heading(sin_cos: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """(..., 2) (sin a, cos a) and (...,) angles phi -> (sin (a + phi), cos (a + phi))."""
    s, c, sp, cp = sin_cos[..., 0], sin_cos[..., 1], phi.sin(), phi.cos()
    return torch.stack([s * cp + c * sp, c * cp - s * sp], dim=-1)


def turn_heading(boxes: torch.Tensor, backwards: torch.Tensor) -> torch.Tensor:
    """Decoded code (..., 10) with the heading turned by pi (sin and cos negated) where ``backwards`` (...,) holds."""
    sign = torch.where(backwards, -1.0, 1.0).to(boxes)[..., None]
    return torch.cat([boxes[..., :6], boxes[..., 6:8] * sign, boxes[..., 8:]], dim=-1)


def apply_heading_flip(boxes: torch.Tensor, flip_logits: torch.Tensor | None) -> torch.Tensor:
    """Ours (``model.heading_flip``): decoded code (..., 10) with the heading turned by pi where the direction
    classifier says the regressed one is backwards; unchanged without a classifier."""
    return boxes if flip_logits is None else turn_heading(boxes, flip_logits > 0)


class HungarianAssigner:
    """One-to-one matching of queries to GT (DETR3D/MV2D HungarianAssigner3D).

    cost = cls_weight * FocalLossCost + reg_weight * L1 over the first ``reg_dims`` (8) code dims,
    computed between the *decoded* prediction code and ``BoxCoder.encode(gt)`` - centres in metres,
    log sizes, sin/cos yaw (velocities excluded) - solved with scipy's linear_sum_assignment.
    """

    def __init__(
        self,
        cls_weight: float = 2.0,
        reg_weight: float = 0.25,
        alpha: float = 0.25,
        gamma: float = 2.0,
        reg_dims: int = 8,
        eps: float = 1e-12,
    ):
        self.cls_weight, self.reg_weight, self.alpha, self.gamma = cls_weight, reg_weight, alpha, gamma
        self.reg_dims, self.eps = reg_dims, eps

    def cost(
        self, cls_logits: torch.Tensor, boxes: torch.Tensor, gt_labels: torch.Tensor, gt_code: torch.Tensor
    ) -> torch.Tensor:
        """(Q, K) logits, (Q, 10) decoded code, (G,) labels, (G, 10) targets -> (Q, G) cost."""
        p = cls_logits.sigmoid()
        # FocalLossCost: pos - neg focal terms of the GT class.
        neg = -(1 - p + self.eps).log() * (1 - self.alpha) * p.pow(self.gamma)
        pos = -(p + self.eps).log() * self.alpha * (1 - p).pow(self.gamma)
        cls_cost = (pos - neg)[:, gt_labels]
        reg_cost = torch.cdist(boxes[:, : self.reg_dims], gt_code[:, : self.reg_dims], p=1)  # BBox3DL1Cost
        return self.cls_weight * cls_cost + self.reg_weight * reg_cost

    @torch.no_grad()
    def assign(
        self, cls_logits: torch.Tensor, boxes: torch.Tensor, gt_labels: torch.Tensor, gt_code: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (query indices, gt indices) of the matched pairs, both (min(Q, G),) long tensors."""
        device = cls_logits.device
        if cls_logits.shape[0] == 0 or gt_labels.shape[0] == 0:
            empty = torch.zeros(0, dtype=torch.long, device=device)
            return empty, empty.clone()
        cost = self.cost(cls_logits.float(), boxes.float(), gt_labels, gt_code.float())
        cost = torch.nan_to_num(cost, nan=100.0, posinf=100.0, neginf=-100.0).cpu().numpy()  # as released
        rows, cols = linear_sum_assignment(cost)
        return (
            torch.as_tensor(rows, dtype=torch.long, device=device),
            torch.as_tensor(cols, dtype=torch.long, device=device),
        )


class DetectionLoss(nn.Module):
    """3D part of the paper's eq. 21: lambda1 * L_cls3d + lambda2 * L_reg3d, summed over decoder layers.

    Per layer: Hungarian matching; sigmoid focal loss (alpha 0.25, gamma 2) over all queries x classes
    (unmatched queries have all-zero targets); L1 between matched decoded code and encoded GT times
    ``code_weights`` (velocities included; non-finite target entries get weight 0). Both are summed and
    divided by the number of matched pairs (= number of valid GT when Q >= G; at least 1), as the
    released ``num_total_pos``. cls_weight 0.2 = 0.1 (per layer) x 2.0 (focal), reg_weight 0.025 =
    0.1 x 0.25 (L1) of the released config (docs/reference.md#paper-settings).

    Returned keys (all scalars, already weighted): ``d{i}.loss_cls3d`` / ``d{i}.loss_reg3d`` per layer,
    ``loss_cls3d`` / ``loss_reg3d`` their sums over layers, and ``loss_3d`` = the total to back-propagate.
    Do not sum all values of the dict (that would count each term twice).
    """

    def __init__(
        self,
        num_classes: int,
        code_weights: Sequence[float] = DEFAULT_CODE_WEIGHTS,
        cls_weight: float = 0.2,
        reg_weight: float = 0.025,
        point_cloud_range: Sequence[float] = DEFAULT_PC_RANGE,
        alpha: float = 0.25,
        gamma: float = 2.0,
        assigner: HungarianAssigner | None = None,
    ):
        super().__init__()
        if len(code_weights) != CODE_SIZE:
            raise ValueError(f"code_weights has {len(code_weights)} values; the box code has {CODE_SIZE}")
        self.num_classes, self.cls_weight, self.reg_weight = num_classes, cls_weight, reg_weight
        self.alpha, self.gamma = alpha, gamma
        self.coder = BoxCoder(point_cloud_range)
        self.assigner = assigner or HungarianAssigner(alpha=alpha, gamma=gamma)
        self.register_buffer("code_weights", torch.tensor(code_weights, dtype=torch.float32), persistent=False)

    def forward(
        self,
        cls_logits: torch.Tensor,
        boxes: torch.Tensor,
        gt: Mapping[str, torch.Tensor],
        avg_factor: float | None = None,
        flip_logits: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """cls_logits (L, Q, K) and decoded boxes (L, Q, 10) of one sample; gt a loader GT dict.

        ``avg_factor`` overrides the normaliser (e.g. the GT count of a whole batch / all ranks). ``flip_logits``
        (L, Q) (ours, ``model.heading_flip``) adds ``d{i}.loss_flip3d``: binary cross-entropy of "the matched
        query's regressed heading is backwards" (cos(GT yaw - regressed yaw) < 0, the regression detached),
        weighted as the classification (``cls_weight``) and divided by the same normaliser.
        """
        cls_logits, boxes = cls_logits.float(), boxes.float()  # fp32 losses under AMP (released force_fp32)
        valid = gt["valid"].bool()
        labels = gt["labels"][valid].long().to(cls_logits.device)
        gt_code = self.coder.encode(*(gt[k][valid].to(boxes) for k in ("centers", "sizes", "yaws", "velocities")))
        finite = torch.isfinite(gt_code)
        weights = self.code_weights.to(boxes) * finite  # released: non-finite (NaN velocity) targets are ignored
        gt_code = torch.nan_to_num(gt_code, nan=0.0, posinf=0.0, neginf=0.0)

        losses: dict[str, torch.Tensor] = {}
        cls_total = reg_total = flip_total = cls_logits.sum() * 0.0  # keeps the graph for zero layers / queries
        for i in range(cls_logits.shape[0]):
            q_idx, g_idx = self.assigner.assign(cls_logits[i].detach(), boxes[i].detach(), labels, gt_code)
            norm = max(float(avg_factor if avg_factor is not None else len(q_idx)), 1.0)
            target = torch.zeros_like(cls_logits[i])
            target[q_idx, labels[g_idx]] = 1.0  # unmatched queries: background = all-zero targets
            focal = (
                sigmoid_focal_loss(cls_logits[i], target, alpha=self.alpha, gamma=self.gamma, reduction="sum") / norm
            )
            l1 = (weights[g_idx] * (boxes[i][q_idx] - gt_code[g_idx]).abs()).sum() / norm
            losses[f"d{i}.loss_cls3d"] = self.cls_weight * torch.nan_to_num(focal)  # lambda1 * L_cls3d
            losses[f"d{i}.loss_reg3d"] = self.reg_weight * torch.nan_to_num(l1)  # lambda2 * L_reg3d
            cls_total = cls_total + losses[f"d{i}.loss_cls3d"]
            reg_total = reg_total + losses[f"d{i}.loss_reg3d"]
            if flip_logits is not None:
                pred, true = boxes[i][q_idx, 6:8].detach(), gt_code[g_idx, 6:8]
                backwards = ((pred * true).sum(-1) < 0).to(
                    boxes
                )  # sign of cos(a - b) = (sin a, cos a) . (sin b, cos b)
                bce = (
                    nn.functional.binary_cross_entropy_with_logits(
                        flip_logits[i][q_idx].float(), backwards, reduction="sum"
                    )
                    / norm
                )
                losses[f"d{i}.loss_flip3d"] = self.cls_weight * torch.nan_to_num(bce)
                flip_total = flip_total + losses[f"d{i}.loss_flip3d"]
        losses["loss_cls3d"], losses["loss_reg3d"] = cls_total, reg_total
        losses["loss_3d"] = cls_total + reg_total
        if flip_logits is not None:
            losses["loss_flip3d"] = flip_total
            losses["loss_3d"] = losses["loss_3d"] + flip_total
        return losses


@torch.no_grad()
def postprocess(
    cls_logits: torch.Tensor,
    boxes: torch.Tensor,
    max_boxes: int = 300,
    score_threshold: float = 0.0,
    post_center_range: Sequence[float] | None = None,
    query_scores: torch.Tensor | None = None,
) -> Detections:
    """NMS-free decoding (released NMSFreeCoder) of one sample's last decoder layer.

    cls_logits (Q, K), boxes (Q, 10) decoded code -> Detections sorted by descending score: sigmoid
    scores over queries x classes, top-``max_boxes``, then ``score >= score_threshold`` and, if given,
    centres inside ``post_center_range`` (x_min, y_min, z_min, x_max, y_max, z_max). ``query_scores`` (Q,), ours
    (``model.box_score = 3d_x_2d``): a per-query factor on the class probabilities (its proposal's 2D score).
    """
    num_classes = cls_logits.shape[-1]
    probabilities = cls_logits.float().sigmoid()
    if query_scores is not None:
        probabilities = probabilities * query_scores.float()[:, None]
    scores = probabilities.reshape(-1)
    scores, index = scores.topk(min(max_boxes, scores.numel()))  # sorted, descending
    labels, query = index % num_classes, index // num_classes
    b = BoxCoder.to_boxes(boxes[query].float())
    keep = scores >= score_threshold
    if post_center_range is not None:
        r = torch.as_tensor(post_center_range, dtype=b["centers"].dtype, device=b["centers"].device)
        keep &= ((b["centers"] >= r[:3]) & (b["centers"] <= r[3:])).all(-1)

    def np64(t: torch.Tensor) -> np.ndarray:
        return t[keep].cpu().double().numpy()

    return Detections(
        centers=np64(b["centers"]),
        sizes=np64(b["sizes"]),
        yaws=np64(b["yaws"]),
        velocities=np64(b["velocities"]),
        scores=np64(scores),
        labels=labels[keep].cpu().numpy().astype(np.int64),
    )
