"""Starting weights from a local file (``model.pretrained``; never downloaded), with a report of every key.

Three kinds of file are recognised by their keys:

- an mmdetection Faster / Mask R-CNN checkpoint (``backbone.*``, ``neck.*``, ``rpn_head.*``, ``roi_head.*``; e.g.
  the nuImages Mask R-CNN R50 the released configs start from): trunk, FPN and Faster R-CNN are converted
  from mmdetection's module names (written from mmdetection's public model definitions,
  docs/reference.md#mmdetection-checkpoints):

  ======================================  ==========================================================
  mmdetection                             ours
  ======================================  ==========================================================
  ``backbone.<resnet key>``               ``backbone.body.<resnet key>`` (same names as torchvision)
  ``neck.lateral_convs.i.conv``           ``backbone.fpn.inner_blocks.j.0`` (j: our index of stage i+1)
  ``neck.fpn_convs.i.conv``               ``backbone.fpn.layer_blocks.j.0``
  ``rpn_head.rpn_conv / rpn_cls / rpn_reg``  ``detector2d.rpn.head.conv.0.0 / cls_logits / bbox_pred``
  ``roi_head.bbox_head.shared_fcs.0 / 1``  ``detector2d.roi_heads.box_head.fc6 / fc7``
  ``roi_head.bbox_head.fc_cls``           ``...box_predictor.cls_score``: background moved from last to first
  ``roi_head.bbox_head.fc_reg``           ``...box_predictor.bbox_pred``: 4 zero rows for the background slot
  ``roi_head.mask_head.*``                skipped (the mask branch has no counterpart)
  ======================================  ==========================================================

  Box deltas need no rescaling: mmdetection's target_stds (0.1, 0.1, 0.2, 0.2) are torchvision's weights
  (10, 10, 5, 5); the RPN uses (1, 1, 1, 1) in both. The RPN must have mmdetection's 3 anchors per location
  (``model.rpn_anchor_scales = [8]``, the paper presets) and DCN offsets need ``model.backbone_dcn``.
- a torchvision / mmdetection ResNet state dict (ImageNet weights): the trunk (``ImageBackbone.load_pretrained``);
- a state dict of our backbone (``body.*`` / ``fpn.*``): the whole backbone.

Strict: a key of the file that maps nowhere, a shape that differs, or a parameter of the loaded parts that the
file does not cover is a ``CheckpointError`` naming them; only what the table says is skipped (plus BN
``num_batches_tracked`` counters and trunk stages / FPN levels this model does not build)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from smv2d.errors import CheckpointError

MMDET_PREFIXES = ("neck.", "rpn_head.", "roi_head.")


@dataclass(frozen=True)
class LoadRecord:
    source: str
    """The key in the file."""
    target: str
    """Our parameter or buffer it went to ('' when skipped)."""
    status: str
    """loaded (copied as is), converted (rearranged, see ``note``), skipped, or initialised (a DCN offset conv
    the file has no weights for: ``source`` is empty)."""
    note: str = ""


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A file's tensors, unwrapped from mmdetection's / torchvision's 'state_dict' / 'model' and DDP's 'module.'."""
    path = Path(path)
    if not path.is_file():
        hint = ""
        if path.name == "latest.pth" and path.parent.parent.name == "work_dirs":  # another run's checkpoint
            hint = f"; `smv2d train {path.parent.name}` writes it"
        raise CheckpointError(f"{path}: starting weights not found (model.pretrained){hint}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle / zip errors, truncated files, non-tensor payloads
        first = next((line.strip() for line in str(e).splitlines() if line.strip()), type(e).__name__)
        raise CheckpointError(
            f"{path}: not a readable weights file (expected a torch state dict of tensors, "
            f"e.g. torchvision's resnet50-*.pth; torch says: {first[:160]})"
        ) from None
    for key in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: not a state dict of tensors")
    return {k.removeprefix("module."): v for k, v in state.items()}


def is_mmdet_detector(state: dict[str, torch.Tensor]) -> bool:
    return any(k.startswith(MMDET_PREFIXES) for k in state)


def load_starting_weights(model: nn.Module, path: str | Path) -> list[LoadRecord]:
    """Load ``path`` into ``model`` (a StereoMV2D) as the module docstring says; returns one record per key."""
    state = read_state_dict(path)
    if is_mmdet_detector(state):
        return load_mmdet_detector(model, state, path)
    loaded = {k: f"backbone.{v}" for k, v in model.backbone.load_state(state, path).items()}
    if getattr(model, "freeze_detector2d", False):  # ours: the frozen image stage brings its 2D detector
        loaded.update(_load_our_detector(model, state, path))
    return [
        LoadRecord(k, loaded[k], "loaded") if k in loaded else LoadRecord(k, "", "skipped", _skip_note(k))
        for k in state
    ]


def _load_our_detector(model: nn.Module, state: dict[str, torch.Tensor], path: str | Path) -> dict[str, str]:
    """The ``detector2d.*`` weights of one of our checkpoints into ``model.detector2d`` (strict: every key, every
    shape), for ``model.freeze_detector2d``."""
    file = {k[len("detector2d.") :]: v for k, v in state.items() if k.startswith("detector2d.")}
    own = model.detector2d.state_dict()
    missing, unexpected = sorted(set(own) - set(file)), sorted(set(file) - set(own))
    wrong = [
        f"{k}: file {tuple(v.shape)} vs model {tuple(own[k].shape)}"
        for k, v in file.items()
        if k in own and v.shape != own[k].shape
    ]
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"{path}: model.freeze_detector2d = true loads the 2D detector of model.pretrained, but it does not fit "
            f"(missing {missing[:3]}, unexpected {unexpected[:3]}, shapes {wrong[:2]}); the file must be a checkpoint "
            "of ours trained with the same model.detector and detector settings (rpn_anchor_scales, box_head_dims, ...)"
        )
    model.detector2d.load_state_dict(file)
    return {f"detector2d.{k}": f"detector2d.{k}" for k in file}


def _skip_note(key: str) -> str:
    """Why a key of a ResNet / backbone state dict (or of one of our checkpoints) was not loaded."""
    if key.startswith(("backbone.", "body.", "fpn.", "conv1.", "bn1.", "layer", "fc.")):
        return "classifier, BN counter or a stage this backbone does not build"
    return "not the image stage (the 3D stage or 2D detector of one of our checkpoints)"


def _fpn_targets(model: nn.Module) -> dict[int, int]:
    """mmdetection FPN input index i (ResNet stage i + 1) -> our FPN block index."""
    stages = [name for name in model.backbone.body.return_layers]  # 'layer2', ... in order
    return {int(name[-1]) - 1: j for j, name in enumerate(stages)}


_SHAPE_HINTS = {
    "rpn_head.rpn_cls": " (mmdetection has 3 anchors per location: set model.rpn_anchor_scales=[8])",
    "rpn_head.rpn_reg": " (mmdetection has 3 anchors per location: set model.rpn_anchor_scales=[8])",
    "neck.": " (set model.fpn_channels to the checkpoint's width)",
    "roi_head.bbox_head.shared_fcs": " (set model.box_head_dims to the checkpoint's, 1024)",
}
_RPN_NAMES = {"rpn_conv": "conv.0.0", "rpn_cls": "cls_logits", "rpn_reg": "bbox_pred"}


class _Conversion:
    """One mmdetection -> smv2d conversion: the converted tensors, a record per file key, the problems found."""

    def __init__(self, model: nn.Module):
        self.model, self.own = model, model.state_dict()
        self.has_frcnn = hasattr(model.detector2d, "roi_heads")
        self.built = {name for name, _ in model.backbone.body.named_children()}
        self.fpn = _fpn_targets(model)
        self.records: list[LoadRecord] = []
        self.new: dict[str, torch.Tensor] = {}
        self.problems: list[str] = []

    def put(self, source: str, target: str, value: torch.Tensor, note: str = "") -> None:
        if target not in self.own:
            self.problems.append(f"{source} -> {target}: no such parameter in this model")
            return
        if value.shape != self.own[target].shape:
            extra = next((h for p, h in _SHAPE_HINTS.items() if source.startswith(p)), "")
            self.problems.append(
                f"{source}: file {tuple(value.shape)} vs {target} {tuple(self.own[target].shape)}{extra}"
            )
            return
        self.new[target] = value
        self.records.append(LoadRecord(source, target, "converted" if note else "loaded", note))

    def skip(self, source: str, note: str) -> None:
        self.records.append(LoadRecord(source, "", "skipped", note))

    def convert(self, key: str, value: torch.Tensor) -> None:
        if key.endswith("num_batches_tracked"):
            self.skip(key, "BN step counter")
        elif key.startswith("backbone."):
            self.backbone(key, value)
        elif m := re.fullmatch(r"neck\.(lateral_convs|fpn_convs)\.(\d+)\.conv\.(weight|bias)", key):
            kind, i, param = m.group(1), int(m.group(2)), m.group(3)
            if i not in self.fpn:
                self.skip(key, f"FPN level of ResNet stage {i + 1} is not built")
                return
            block = "inner_blocks" if kind == "lateral_convs" else "layer_blocks"
            self.put(key, f"backbone.fpn.{block}.{self.fpn[i]}.0.{param}", value)
        elif m := re.fullmatch(r"rpn_head\.(rpn_conv|rpn_cls|rpn_reg)\.(weight|bias)", key):
            if not self.has_frcnn:
                self.skip(key, "model.detector is not faster_rcnn")
            else:
                self.put(key, f"detector2d.rpn.head.{_RPN_NAMES[m.group(1)]}.{m.group(2)}", value)
        elif m := re.fullmatch(r"roi_head\.bbox_head\.(shared_fcs\.[01]|fc_cls|fc_reg)\.(weight|bias)", key):
            self.bbox_head(key, value, m.group(1), m.group(2))
        elif key.startswith(("roi_head.mask_head.", "roi_head.mask_roi_extractor.")):
            self.skip(key, "Mask R-CNN mask branch: no counterpart")
        else:
            self.problems.append(f"{key}: no counterpart in this model")

    def backbone(self, key: str, value: torch.Tensor) -> None:
        name = key[len("backbone.") :]
        stage = name.split(".")[0]
        if stage.startswith("layer") and stage not in self.built:
            self.skip(key, f"ResNet {stage} is not built (no FPN level reads it)")
        elif name.startswith("fc."):
            self.skip(key, "ImageNet classifier")
        elif ".conv_offset." in name and f"backbone.body.{name}" not in self.own:
            self.problems.append(f"{key}: a DCN offset, but this backbone has none (set model.backbone_dcn=true)")
        else:
            self.put(key, f"backbone.body.{name}", value)

    def bbox_head(self, key: str, value: torch.Tensor, layer: str, param: str) -> None:
        if not self.has_frcnn:
            self.skip(key, "model.detector is not faster_rcnn")
            return
        head = "detector2d.roi_heads"
        if layer.startswith("shared_fcs"):
            self.put(key, f"{head}.box_head.fc{6 + int(layer[-1])}.{param}", value)
            return
        classes = self.model.detector2d.num_classes
        file_classes = value.shape[0] - 1 if layer == "fc_cls" else value.shape[0] // 4
        if layer == "fc_reg" and value.shape[0] == 4:  # reg_class_agnostic: one box for every class
            self.put(
                key,
                f"{head}.box_predictor.bbox_pred.{param}",
                value.repeat(classes + 1, *([1] * (value.dim() - 1))),
                "class-agnostic deltas repeated for every class (and the background slot)",
            )
        elif file_classes != classes:
            self.skip(
                key, f"class layer of {file_classes} classes; this model has {classes}: left at its initialisation"
            )
        elif layer == "fc_cls":
            self.put(
                key,
                f"{head}.box_predictor.cls_score.{param}",
                torch.cat([value[-1:], value[:-1]]),
                "background class moved from last (mmdetection) to first (torchvision)",
            )
        else:
            self.put(
                key,
                f"{head}.box_predictor.bbox_pred.{param}",
                torch.cat([value.new_zeros(4, *value.shape[1:]), value]),
                "4 zero rows prepended for torchvision's background slot",
            )

    def check_coverage(self, state: dict[str, torch.Tensor]) -> None:
        """Every parameter of the parts the file loads must come from the file (DCN offsets may start at zero)."""
        covered = ["backbone.body.", "backbone.fpn."] + (
            ["detector2d.rpn.", "detector2d.roi_heads."] if self.has_frcnn else []
        )
        class_layers = {
            r.source.rsplit(".", 1)[0] for r in self.records if r.status == "skipped" and "class layer" in r.note
        }
        uncovered = [
            k
            for k in self.own
            if k.startswith(tuple(covered))
            and k not in self.new
            and not k.endswith("num_batches_tracked")
            and not (class_layers and ".box_predictor." in k)
        ]
        if not any(".conv_offset." in k for k in state):  # a plain ResNet checkpoint into the DCN backbone (as mmdet)
            offsets = [k for k in uncovered if ".conv_offset." in k]
            self.records += [
                LoadRecord("", k, "initialised", "DCN offsets not in the file: zero (offsets 0, mask 0.5), as mmcv")
                for k in offsets
            ]
            uncovered = [k for k in uncovered if ".conv_offset." not in k]
        if uncovered:
            self.problems.append(
                f"{len(uncovered)} parameters of the loaded parts are not in the file, e.g. {uncovered[:3]}"
            )


def load_mmdet_detector(model: nn.Module, state: dict[str, torch.Tensor], path: str | Path) -> list[LoadRecord]:
    conversion = _Conversion(model)
    for key, value in state.items():
        conversion.convert(key, value)
    conversion.check_coverage(state)
    problems = conversion.problems
    if problems:
        raise CheckpointError(
            f"{path}: mmdetection checkpoint does not fit this model: "
            + "; ".join(problems[:4])
            + (f" (and {len(problems) - 4} more)" if len(problems) > 4 else "")
        )
    model.load_state_dict(conversion.new, strict=False)
    return conversion.records


def write_load_report(records: list[LoadRecord], path: str | Path) -> Path:
    """``pretrained_load.csv``: one row per key of the file (source, target, status, note)."""
    import pandas as pd

    from smv2d.utils.io import atomic_write_text

    df = pd.DataFrame([r.__dict__ for r in records], columns=["source", "target", "status", "note"])
    return atomic_write_text(Path(path), df.to_csv(index=False))


def summary(records: list[LoadRecord]) -> str:
    counts = {s: sum(r.status == s for r in records) for s in ("loaded", "converted", "skipped", "initialised")}
    notes = sorted({r.note for r in records if r.status in ("skipped", "initialised")})
    return (
        f"{counts['loaded']} keys loaded, {counts['converted']} converted, {counts['skipped']} skipped"
        + (f", {counts['initialised']} initialised" if counts["initialised"] else "")
        + (f" ({'; '.join(notes)})" if notes else "")
    )
