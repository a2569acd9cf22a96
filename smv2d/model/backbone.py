"""Image backbone: a torchvision ResNet trunk + a torchvision FPN, shared by the 2D detector and the
3D stage (paper Fig. 2, first box).

Feature levels are named after the FPN paper's convention, ``p<l>`` has stride ``2**l``:
``p2`` (4), ``p3`` (8), ``p4`` (16), ``p5`` (32), ``p6`` (64); ``feature_name(stride)`` maps one to the other.
``p6`` is no ResNet stage's: it is ``p5`` max-pooled by 2 (torchvision's ``LastLevelMaxPool``, mmdetection's FPN with
``num_outs=5`` and no extra convs), the fifth level of the paper's Faster R-CNN RPN.

Weights never come from a hub: ``pretrained`` is a local file (torchvision / mmdet ResNet state
dict, or a state dict of this whole module), see ``ImageBackbone.load_pretrained``.
"""

from __future__ import annotations

from collections import OrderedDict
from contextlib import nullcontext
from pathlib import Path
from typing import Sequence

import torch
import torchvision
from torch import nn
from torchvision.models._utils import IntermediateLayerGetter
from torchvision.ops import FeaturePyramidNetwork, deform_conv2d
from torchvision.ops.feature_pyramid_network import LastLevelMaxPool
from torchvision.ops.misc import FrozenBatchNorm2d

from smv2d.errors import CheckpointError, ConfigError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_RESNETS = ("resnet18", "resnet34", "resnet50", "resnet101")
_STAGE_STRIDES = {"layer1": 4, "layer2": 8, "layer3": 16, "layer4": 32}
POOLED_STRIDE = 64
"""The extra level max-pooled from stride 32 (no ResNet stage of its own)."""


def feature_name(stride: int) -> str:
    """Name of the FPN level at an image stride (4 -> 'p2', 16 -> 'p4', 64 -> 'p6')."""
    if stride not in (*_STAGE_STRIDES.values(), POOLED_STRIDE):
        raise ConfigError(f"stride {stride} is not an FPN level; valid: 4, 8, 16, 32, 64")
    return f"p{stride.bit_length() - 1}"


def normalize_images(images: torch.Tensor) -> torch.Tensor:
    """uint8 RGB images (..., 3, H, W) -> float, ImageNet mean/std normalised (torchvision weights' convention)."""
    mean = images.new_tensor(IMAGENET_MEAN, dtype=torch.float32).view(3, 1, 1)
    std = images.new_tensor(IMAGENET_STD, dtype=torch.float32).view(3, 1, 1)
    return (images.float() / 255.0 - mean) / std


class ModulatedDeformConv2d(nn.Module):
    """DCNv2 (modulated deformable convolution) as mmcv's ``ModulatedDeformConv2dPack``, on torchvision's
    ``deform_conv2d``: ``conv_offset`` predicts 3 k^2 channels, the first 2 k^2 are the (dy, dx) offsets per
    kernel tap and the last k^2 the mask logits (sigmoid). ``conv_offset`` starts at zero (offsets 0, mask 0.5),
    as mmcv's; parameter names (``weight``, ``conv_offset.*``) are mmdetection's, so its checkpoints load."""

    def __init__(self, conv: nn.Conv2d):
        super().__init__()
        self.stride, self.padding, self.dilation = conv.stride, conv.padding, conv.dilation
        k = conv.kernel_size
        self.weight = nn.Parameter(conv.weight.detach().clone())
        self.bias = None if conv.bias is None else nn.Parameter(conv.bias.detach().clone())
        self.conv_offset = nn.Conv2d(
            conv.in_channels, 3 * k[0] * k[1], k, conv.stride, conv.padding, conv.dilation, bias=True
        )
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        o1, o2, mask = torch.chunk(self.conv_offset(x), 3, dim=1)
        offset = torch.cat((o1, o2), dim=1)
        return deform_conv2d(
            x, offset, self.weight, self.bias, self.stride, self.padding, self.dilation, mask.sigmoid()
        )


def _deformable(resnet: nn.Module, stages: Sequence[str] = ("layer3", "layer4")) -> None:
    """Replace the 3x3 ``conv2`` of every block of ``stages`` by a DCNv2 (mmdetection's ``dcn`` +
    ``stage_with_dcn=(False, False, True, True)``); ResNet-18/34 blocks have no conv2 of that role."""
    for stage in stages:
        for block in getattr(resnet, stage):
            if not isinstance(block, torchvision.models.resnet.Bottleneck):
                raise ConfigError("model.backbone_dcn needs a Bottleneck ResNet (resnet50 / resnet101)")
            block.conv2 = ModulatedDeformConv2d(block.conv2)


class ImageBackbone(nn.Module):
    """ResNet + FPN: float images (N, 3, H, W) -> OrderedDict name -> (N, out_channels, H/s, W/s).

    ``frozen_stages``: 0 freezes nothing, k freezes the stem and ``layer1..layerk`` (their weights get
    ``requires_grad=False`` and their BatchNorms stay in eval mode). ``frozen_bn``: every BatchNorm of the
    trunk is a ``FrozenBatchNorm2d`` (fixed statistics and affine). The FPN is never frozen.
    """

    def __init__(
        self,
        depth: str = "resnet50",
        out_channels: int = 256,
        strides: Sequence[int] = (4, 8, 16, 32),
        frozen_stages: int = 1,
        frozen_bn: bool = True,
        pretrained: str = "",
        bf16: bool = False,
        dcn: bool = False,
    ):
        super().__init__()
        self.bf16 = bf16
        if depth not in _RESNETS:
            raise ConfigError(f"backbone {depth!r} is not supported; valid: {', '.join(_RESNETS)}")
        if not 0 <= frozen_stages <= 4:
            raise ConfigError(f"frozen_stages {frozen_stages} must be in 0..4")
        strides = sorted(set(strides))
        pooled = POOLED_STRIDE in strides
        stages = [k for k, s in _STAGE_STRIDES.items() if s in strides]
        if len(stages) + pooled != len(strides) or (pooled and "layer4" not in stages):
            raise ConfigError(f"strides {list(strides)} must be a subset of 4, 8, 16, 32, 64 (64 needs 32)")
        norm = FrozenBatchNorm2d if frozen_bn else nn.BatchNorm2d
        resnet = getattr(torchvision.models, depth)(weights=None, norm_layer=norm)
        if dcn and depth in ("resnet50", "resnet101"):  # the paper's DCN is for ResNet-50 / 101 (Sec. IV-B)
            _deformable(resnet)
        self.strides: OrderedDict[str, int] = OrderedDict(
            (feature_name(s), s) for s in [_STAGE_STRIDES[k] for k in stages] + [POOLED_STRIDE] * pooled
        )
        self.out_channels = out_channels
        # IntermediateLayerGetter keeps the trunk up to the last returned stage (drops avgpool / fc), so its
        # parameter names are the ResNet's own ('conv1.weight', 'layer1.0.bn1.weight', ...).
        self.body = IntermediateLayerGetter(resnet, {k: feature_name(_STAGE_STRIDES[k]) for k in stages})
        widths = {k: getattr(resnet, k)[-1].conv1.in_channels for k in stages}  # stage outputs (64..2048)
        self.fpn = FeaturePyramidNetwork(
            [widths[k] for k in stages], out_channels, extra_blocks=LastLevelMaxPool() if pooled else None
        )
        self.frozen_stages = frozen_stages
        frozen_names = ["conv1", "bn1"] + [f"layer{i}" for i in range(1, frozen_stages + 1)] if frozen_stages else []
        self._frozen = [m for name, m in self.body.named_children() if name in frozen_names]
        for module in self._frozen:
            module.requires_grad_(False)
        # channels-last convolutions are 1.2-1.7x faster with oneDNN on the CPU (and the layout AMP prefers
        # on CUDA); the outputs are returned contiguous for roi_align and the 3D stage.
        self.to(memory_format=torch.channels_last)
        if pretrained:
            self.load_pretrained(pretrained)

    def channels(self) -> dict[str, int]:
        """Channels of every output level (all equal to ``out_channels``)."""
        return {name: self.out_channels for name in self.strides}

    def train(self, mode: bool = True) -> "ImageBackbone":
        super().train(mode)
        for module in self._frozen:  # frozen stages keep their BN statistics (mmdet's behaviour)
            module.eval()
        return self

    def forward(self, images: torch.Tensor) -> OrderedDict[str, torch.Tensor]:
        # (no context at all without bf16: an autocast(enabled=False) would switch a caller's CUDA AMP off)
        with torch.autocast(images.device.type, dtype=torch.bfloat16) if self.bf16 else nullcontext():
            features = self.fpn(self.body(images.contiguous(memory_format=torch.channels_last)))
        # (LastLevelMaxPool names its level 'pool': the levels are named by stride, in order)
        return OrderedDict((name, f.float().contiguous()) for name, f in zip(self.strides, features.values()))

    def load_pretrained(self, path: str | Path) -> None:
        """Load a ResNet state dict (torchvision, or mmdet with a 'state_dict' / 'backbone.' wrapper) into
        the trunk, or a state dict of this whole module (keys 'body.*' / 'fpn.*').

        Strict: missing or unexpected keys and shape mismatches raise ``CheckpointError``; only a ResNet's
        classifier ('fc.*'), BN 'num_batches_tracked' counters and trunk stages this backbone does not
        build (e.g. layer4 when stride 32 is not an output) are tolerated."""
        from smv2d.model.mmdet_weights import read_state_dict

        self.load_state(read_state_dict(path), path)

    def load_state(self, state: dict[str, torch.Tensor], path: str | Path) -> dict[str, str]:
        """``load_pretrained`` on a state dict already read from ``path``; returns file key -> the key of this
        module it was loaded into (the file's other keys were tolerated and skipped)."""
        original = {k: k for k in state}
        if any(k.startswith("backbone.") for k in state):
            original = {k[len("backbone.") :]: k for k in state if k.startswith("backbone.")}
            state = {k[len("backbone.") :]: v for k, v in state.items() if k.startswith("backbone.")}
        whole = any(k.startswith(("body.", "fpn.")) for k in state)
        target = self if whole else self.body
        own = target.state_dict()
        built = dict(self.body.named_children())
        ignorable = ("fc.",) + tuple(f"layer{i}." for i in range(1, 5) if f"layer{i}" not in built)
        if whole:
            ignorable = tuple("body." + p for p in ignorable)
        state = {
            k: v for k, v in state.items() if not k.startswith(ignorable) and not k.endswith("num_batches_tracked")
        }
        own_keys = {k for k in own if not k.endswith("num_batches_tracked")}
        missing, unexpected = sorted(own_keys - set(state)), sorted(set(state) - own_keys)
        wrong = [
            f"{k}: file {tuple(v.shape)} vs model {tuple(own[k].shape)}"
            for k, v in state.items()
            if k in own and v.shape != own[k].shape
        ]
        problems = (
            ([f"missing {len(missing)} keys, e.g. {missing[:3]}"] if missing else [])
            + ([f"unexpected {len(unexpected)} keys, e.g. {unexpected[:3]}"] if unexpected else [])
            + ([f"{len(wrong)} shape mismatches, e.g. {wrong[:2]}"] if wrong else [])
        )
        if problems:
            raise CheckpointError(
                f"{path}: weights do not match {type(self).__name__} "
                f"({'whole backbone' if whole else 'ResNet trunk'}): " + "; ".join(problems)
            )
        target.load_state_dict(state, strict=False)  # num_batches_tracked may be absent either way
        return {original[k]: ("" if whole else "body.") + k for k in state}


def build_backbone(cfg, strides: Sequence[int] = (4, 8, 16, 32)) -> ImageBackbone:
    """ImageBackbone from a ``ModelConfig`` (backbone, fpn_channels, frozen_stages, frozen_bn, bf16, dcn); the
    starting weights (``model.pretrained``) are loaded by the trainer (``smv2d.model.mmdet_weights``)."""
    return ImageBackbone(
        cfg.backbone, cfg.fpn_channels, strides, cfg.frozen_stages, cfg.frozen_bn, "", cfg.image_bf16, cfg.backbone_dcn
    )
