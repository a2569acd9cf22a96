"""The paper's starting weights: an mmdetection Mask R-CNN R50 checkpoint (built here with mmdetection's key
names and shapes, from its model definitions) converted into our backbone + FPN + Faster R-CNN, every key
accounted for, converted layers computing what mmdetection's compute; and the DCNv2 backbone."""

import math
import warnings

import pytest
import torch
import torch.nn.functional as F
import torchvision

from smv2d.config import PRESETS, apply_overrides
from smv2d.errors import CheckpointError
from smv2d.model.backbone import ModulatedDeformConv2d
from smv2d.model.build import build_model
from smv2d.model.mmdet_weights import load_starting_weights, summary, write_load_report

NUM_CLASSES = 10  # nuImages' classes are nuScenes' ten, in the same order


def mmdet_mask_rcnn_r50(dcn: bool = False, num_classes: int = NUM_CLASSES) -> dict[str, torch.Tensor]:
    """mmdetection's mask_rcnn_r50_fpn (ResNet-50 pytorch style, FPN 256 x 4 inputs, RPN with 3 anchors,
    Shared2FCBBoxHead 1024, FCNMaskHead with 4 convs), as its checkpoint's 'state_dict', random values."""
    g = torch.Generator().manual_seed(0)

    def t(*shape, positive=False):
        v = torch.randn(*shape, generator=g) * 0.05
        return v.abs() + 0.5 if positive else v

    sd = {}
    for k, v in torchvision.models.resnet50(weights=None).state_dict().items():  # mmdet's ResNet names are these
        if k.startswith("fc."):
            continue
        sd[f"backbone.{k}"] = (
            t(*v.shape, positive=k.endswith(("running_var", "bn1.weight", "bn2.weight", "bn3.weight")))
            if v.dtype.is_floating_point
            else v
        )
        if dcn and k.endswith("conv2.weight") and k.startswith(("layer3.", "layer4.")):
            sd[f"backbone.{k[: -len('weight')]}conv_offset.weight"] = t(27, v.shape[1], 3, 3)
            sd[f"backbone.{k[: -len('weight')]}conv_offset.bias"] = t(27)
    for i, c in enumerate((256, 512, 1024, 2048)):
        sd[f"neck.lateral_convs.{i}.conv.weight"], sd[f"neck.lateral_convs.{i}.conv.bias"] = t(256, c, 1, 1), t(256)
        sd[f"neck.fpn_convs.{i}.conv.weight"], sd[f"neck.fpn_convs.{i}.conv.bias"] = t(256, 256, 3, 3), t(256)
    sd["rpn_head.rpn_conv.weight"], sd["rpn_head.rpn_conv.bias"] = t(256, 256, 3, 3), t(256)
    sd["rpn_head.rpn_cls.weight"], sd["rpn_head.rpn_cls.bias"] = t(3, 256, 1, 1), t(3)
    sd["rpn_head.rpn_reg.weight"], sd["rpn_head.rpn_reg.bias"] = t(12, 256, 1, 1), t(12)
    b = "roi_head.bbox_head"
    sd[f"{b}.shared_fcs.0.weight"], sd[f"{b}.shared_fcs.0.bias"] = t(1024, 256 * 7 * 7), t(1024)
    sd[f"{b}.shared_fcs.1.weight"], sd[f"{b}.shared_fcs.1.bias"] = t(1024, 1024), t(1024)
    sd[f"{b}.fc_cls.weight"], sd[f"{b}.fc_cls.bias"] = t(num_classes + 1, 1024), t(num_classes + 1)
    sd[f"{b}.fc_reg.weight"], sd[f"{b}.fc_reg.bias"] = t(4 * num_classes, 1024), t(4 * num_classes)
    m = "roi_head.mask_head"
    for i in range(4):
        sd[f"{m}.convs.{i}.conv.weight"], sd[f"{m}.convs.{i}.conv.bias"] = t(256, 256, 3, 3), t(256)
    sd[f"{m}.upsample.weight"], sd[f"{m}.upsample.bias"] = t(256, 256, 2, 2), t(256)
    sd[f"{m}.conv_logits.weight"], sd[f"{m}.conv_logits.bias"] = t(num_classes, 256, 1, 1), t(num_classes)
    return sd


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    sd = mmdet_mask_rcnn_r50()
    path = tmp_path_factory.mktemp("mmdet") / "mask_rcnn_r50_fpn_1x_nuim.pth"
    torch.save({"meta": {"CLASSES": []}, "state_dict": sd}, path)
    return path, sd


def paper_model(*overrides):
    """The paper preset, plain ResNet-50 (the checkpoint of these tests has no DCN offsets; the DCN tests set true)."""
    with warnings.catch_warnings():  # frozen BN without pretrained weights: the weights are loaded next
        warnings.simplefilter("ignore")
        sets = ["model.decoder_layers=1", "model.backbone_dcn=false", *overrides]
        return build_model(apply_overrides(PRESETS["stereomv2d-s-r50"], sets)).eval()


def test_an_mmdet_mask_rcnn_loads_with_every_key_accounted_for(checkpoint, tmp_path):
    path, sd = checkpoint
    model = paper_model()
    records = load_starting_weights(model, path)
    assert sorted(r.source for r in records) == sorted(sd), "one record per key of the file"
    status = {r.source: r for r in records}
    assert all(status[k].status == "skipped" and "mask branch" in status[k].note for k in sd if ".mask_head." in k)
    assert status["roi_head.bbox_head.fc_cls.weight"].status == "converted"
    assert status["roi_head.bbox_head.fc_reg.weight"].status == "converted"
    assert status["backbone.layer3.5.conv3.weight"].target == "backbone.body.layer3.5.conv3.weight"
    assert status["neck.fpn_convs.2.conv.weight"].target == "backbone.fpn.layer_blocks.2.0.weight"
    assert {  # the paper's five levels: every FPN conv of the file (stride 64 is a max-pool, no weights)
        r.status
        for r in records
        if r.source.startswith(("backbone.", "rpn_head.", "neck.fpn", "neck.lat"))
        and not r.source.endswith("num_batches_tracked")
    } == {"loaded"}
    three = {r.source: r for r in load_starting_weights(paper_model("model.detector_strides=[8, 16, 32]"), path)}
    assert three["neck.lateral_convs.0.conv.weight"].status == "skipped"  # stride 4: no FPN level built
    assert three["neck.fpn_convs.2.conv.weight"].target == "backbone.fpn.layer_blocks.1.0.weight"  # stage 3 = our 2nd
    assert torch.equal(model.backbone.body.layer4[2].conv2.weight, sd["backbone.layer4.2.conv2.weight"])
    assert torch.equal(model.backbone.body.layer2[0].bn1.running_var, sd["backbone.layer2.0.bn1.running_var"])
    assert torch.equal(model.detector2d.rpn.head.cls_logits.weight, sd["rpn_head.rpn_cls.weight"])
    report = write_load_report(records, tmp_path / "pretrained_load.csv").read_text()
    assert report.count("\n") == len(sd) + 1 and "background class moved" in report
    assert summary(records).startswith(f"{sum(r.status == 'loaded' for r in records)} keys loaded, 4 converted")


def _mmdet_delta2bbox(rois, deltas, stds=(0.1, 0.1, 0.2, 0.2)):
    """mmdetection's DeltaXYWHBBoxCoder.decode (v2: no +1), written from its definition."""
    d = deltas * deltas.new_tensor(stds)
    clip = abs(math.log(16 / 1000))
    dx, dy, dw, dh = d.unbind(-1)
    dw, dh = dw.clamp(-clip, clip), dh.clamp(-clip, clip)
    px, py = ((rois[:, 0] + rois[:, 2]) * 0.5)[:, None], ((rois[:, 1] + rois[:, 3]) * 0.5)[:, None]
    pw, ph = (rois[:, 2] - rois[:, 0])[:, None], (rois[:, 3] - rois[:, 1])[:, None]
    gx, gy, gw, gh = px + pw * dx, py + ph * dy, pw * dw.exp(), ph * dh.exp()
    return torch.stack([gx - gw * 0.5, gy - gh * 0.5, gx + gw * 0.5, gy + gh * 0.5], -1)


def test_the_converted_box_head_scores_and_decodes_as_mmdetections(checkpoint):
    path, sd = checkpoint
    model = paper_model()
    load_starting_weights(model, path)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(12, 256, 7, 7, generator=g)
    xy = torch.rand(12, 2, generator=g) * torch.tensor([1200.0, 400.0])
    rois = torch.cat([xy, xy + 20 + torch.rand(12, 2, generator=g) * 150], 1)

    b = "roi_head.bbox_head"
    h = F.relu(F.linear(x.flatten(1), sd[f"{b}.shared_fcs.0.weight"], sd[f"{b}.shared_fcs.0.bias"]))
    h = F.relu(F.linear(h, sd[f"{b}.shared_fcs.1.weight"], sd[f"{b}.shared_fcs.1.bias"]))
    scores_mm = F.linear(h, sd[f"{b}.fc_cls.weight"], sd[f"{b}.fc_cls.bias"]).softmax(-1)[:, :NUM_CLASSES]  # bg last
    boxes_mm = _mmdet_delta2bbox(
        rois, F.linear(h, sd[f"{b}.fc_reg.weight"], sd[f"{b}.fc_reg.bias"]).view(12, NUM_CLASSES, 4)
    )

    rh = model.detector2d.roi_heads
    with torch.no_grad():
        cls, reg = rh.box_predictor(rh.box_head(x))
        boxes = rh.box_coder.decode(reg, [rois]).view(12, NUM_CLASSES + 1, 4)
    torch.testing.assert_close(cls.softmax(-1)[:, 1:], scores_mm, atol=1e-6, rtol=1e-5)  # bg first in torchvision
    torch.testing.assert_close(boxes[:, 1:], boxes_mm, atol=1e-3, rtol=1e-5)


def test_the_converted_fpn_computes_mmdetections_fpn(checkpoint):
    path, sd = checkpoint
    model = paper_model()
    load_starting_weights(model, path)
    g = torch.Generator().manual_seed(2)
    inputs = {
        f"layer{i}": torch.randn(1, c, 128 // 2**i, 256 // 2**i, generator=g)
        for i, c in ((1, 256), (2, 512), (3, 1024), (4, 2048))
    }
    lat = [
        F.conv2d(
            inputs[f"layer{i + 1}"], sd[f"neck.lateral_convs.{i}.conv.weight"], sd[f"neck.lateral_convs.{i}.conv.bias"]
        )
        for i in range(4)
    ]
    for i in (3, 2, 1):  # mmdetection's top-down path: nearest upsampling to the finer size, added
        lat[i - 1] = lat[i - 1] + F.interpolate(lat[i], size=lat[i - 1].shape[2:], mode="nearest")
    ref = [
        F.conv2d(lat[j], sd[f"neck.fpn_convs.{j}.conv.weight"], sd[f"neck.fpn_convs.{j}.conv.bias"], padding=1)
        for j in range(4)
    ]
    ref.append(F.max_pool2d(ref[-1], 1, stride=2))  # mmdetection's FPN, num_outs=5 without extra convs
    with torch.no_grad():
        ours = model.backbone.fpn({f"p{i + 1}": inputs[f"layer{i}"] for i in (1, 2, 3, 4)})
    assert len(ours) == 5
    for a, b in zip(ours.values(), ref):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


def test_what_does_not_fit_is_named(checkpoint, tmp_path):
    path, sd = checkpoint
    with pytest.raises(
        CheckpointError, match=r"rpn_head.rpn_cls.weight: file \(3, 256, 1, 1\) vs .*model.rpn_anchor_scales=\[8\]"
    ):
        load_starting_weights(paper_model("model.rpn_anchor_scales=[2, 4, 8]"), path)
    for name, change, message in (
        (
            "missing",
            lambda d: d.pop("backbone.layer3.1.conv2.weight"),
            "not in the file, e.g. \\['backbone.body.layer3.1.conv2.weight'\\]",
        ),
        (
            "extra",
            lambda d: d.update({"roi_head.bbox_head.fc_extra.weight": torch.zeros(2)}),
            "fc_extra.weight: no counterpart",
        ),
        (
            "dcn",
            lambda d: d.update({"backbone.layer3.0.conv2.conv_offset.weight": torch.zeros(27, 256, 3, 3)}),
            "a DCN offset, but this backbone has none \\(set model.backbone_dcn=true\\)",
        ),
    ):
        bad = dict(sd)
        change(bad)
        torch.save({"state_dict": bad}, tmp_path / f"{name}.pth")
        with pytest.raises(CheckpointError, match=message):
            load_starting_weights(paper_model(), tmp_path / f"{name}.pth")
    # another class set (AV2's 26): the class layers are skipped, and said so
    av2 = paper_model("data.dataset=av2", "data.version=")
    records = load_starting_weights(av2, path)
    assert {r.source for r in records if "class layer of 10 classes; this model has 26" in r.note} == {
        f"roi_head.bbox_head.{layer}.{p}" for layer in ("fc_cls", "fc_reg") for p in ("weight", "bias")
    }


def test_dcnv2_is_a_plain_conv_at_zero_offsets_and_follows_its_offsets():
    g = torch.Generator().manual_seed(3)
    conv = torch.nn.Conv2d(8, 4, 3, padding=1, bias=False)
    dcn = ModulatedDeformConv2d(conv)
    x = torch.randn(1, 8, 10, 12, generator=g)
    with torch.no_grad():
        torch.testing.assert_close(dcn(x), 0.5 * conv(x), atol=1e-5, rtol=1e-5)  # mmcv's init: mask sigmoid(0)
        dcn.conv_offset.bias[18:] = 30.0  # mask ~ 1
        torch.testing.assert_close(dcn(x), conv(x), atol=1e-5, rtol=1e-5)
        dcn.conv_offset.bias[:18].view(9, 2)[:, 1] = 1.0  # every tap one pixel to the right (dx = +1)
        shifted = conv(torch.cat([x[..., 1:], torch.zeros_like(x[..., :1])], -1))
        torch.testing.assert_close(dcn(x)[..., 1:-1], shifted[..., 1:-1], atol=1e-4, rtol=1e-4)  # (borders: padding)


def test_the_dcn_backbone_loads_its_offsets_and_trains_one_step(tmp_path, nuscenes_world):
    sd = mmdet_mask_rcnn_r50(dcn=True)
    torch.save({"state_dict": sd}, tmp_path / "dcn.pth")
    model = paper_model("model.backbone_dcn=true")
    records = load_starting_weights(model, tmp_path / "dcn.pth")
    offsets = [r for r in records if ".conv_offset." in r.source]
    assert len(offsets) == 2 * (6 + 3) and {r.status for r in offsets} == {"loaded"}  # every block of stages 3-4
    assert torch.equal(
        model.backbone.body.layer4[1].conv2.conv_offset.weight, sd["backbone.layer4.1.conv2.conv_offset.weight"]
    )

    # the plain nuImages checkpoint (no offsets) into the DCN backbone: offsets start at zero, as mmcv's
    torch.save({"state_dict": mmdet_mask_rcnn_r50()}, tmp_path / "plain.pth")
    records = load_starting_weights(paper_model("model.backbone_dcn=true"), tmp_path / "plain.pth")
    assert len([r for r in records if r.status == "initialised" and ".conv_offset." in r.target]) == 2 * (6 + 3)

    from test_engine import tiny

    from smv2d.engine.train import Trainer

    cfg = tiny(
        nuscenes_world,
        "nuscenes",
        "model.backbone=resnet50",
        "model.backbone_dcn=true",
        "train.max_iters=1",
        "model.fpn_strides=[8, 16, 32]",
    )
    trainer = Trainer(cfg, tmp_path / "w", progress=False)
    before = trainer.model.backbone.body.layer3[0].conv2.conv_offset.weight.detach().clone()
    trainer.run()
    after = trainer.model.backbone.body.layer3[0].conv2.conv_offset.weight
    assert not torch.equal(before, after), "the offsets receive gradients"


def test_a_missing_checkpoint_of_another_run_names_the_command_that_writes_it(tmp_path):
    from smv2d.model.mmdet_weights import read_state_dict

    missing = tmp_path / "work_dirs" / "synth-cpu-image" / "latest.pth"
    with pytest.raises(
        CheckpointError,
        match=r"latest.pth: starting weights not found \(model.pretrained\); "
        r"`smv2d train synth-cpu-image` writes it",
    ):
        read_state_dict(missing)
    with pytest.raises(CheckpointError, match=r"weights.pth: starting weights not found \(model.pretrained\)$"):
        read_state_dict(tmp_path / "weights.pth")


def test_one_of_our_checkpoints_gives_its_image_stage_and_says_what_it_left(tmp_path):
    tiny = [
        "model.fpn_channels=32",
        "model.embed_dims=32",
        "model.num_heads=2",
        "model.ffn_dims=64",
        "model.decoder_layers=1",
        "model.pe_depth_bins=8",
    ]
    torch.manual_seed(0)
    trained = build_model(apply_overrides(PRESETS["synth-cpu"], tiny))
    torch.save({"model": trained.state_dict(), "iteration": 3}, tmp_path / "latest.pth")
    torch.manual_seed(1)
    fresh = build_model(apply_overrides(PRESETS["synth-cpu"], tiny))
    records = load_starting_weights(fresh, tmp_path / "latest.pth")
    assert all(torch.equal(v, trained.backbone.state_dict()[k]) for k, v in fresh.backbone.state_dict().items())
    skipped = {r.source: r.note for r in records if r.status == "skipped" and "num_batches_tracked" not in r.source}
    assert skipped and all(not k.startswith("backbone.") for k in skipped)  # the 3D stage, left to the new run
    assert set(skipped.values()) == {"not the image stage (the 3D stage or 2D detector of one of our checkpoints)"}
