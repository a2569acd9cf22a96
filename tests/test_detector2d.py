"""Backbone + FPN, the three 2D detectors and the proposal rules (smv2d.model.backbone / detector2d)."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
import torchvision
from torchvision.ops.misc import FrozenBatchNorm2d

from smv2d.config.schema import ModelConfig
from smv2d.errors import CheckpointError, ConfigError, DataError
from smv2d.model.backbone import ImageBackbone, build_backbone, feature_name, normalize_images
from smv2d.model.detector2d import OracleDetector, build_detector2d, select_proposals

W, H, N = 128, 64, 6
CFG = ModelConfig(
    backbone="resnet18",
    fpn_channels=32,
    embed_dims=32,
    frozen_stages=1,
    frozen_bn=False,
    rpn_post_nms_top_n=50,
    box_batch_size_per_image=32,
    box_head_dims=64,
    proposal_score_thr=0.0,
    detector_strides=(8, 16, 32),  # the CPU presets' levels and anchors (the paper's five levels: below)
    rpn_anchor_scales=(2, 4, 8),
    backbone_dcn=False,
)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One intra-op thread: on a 2-core machine shared with another busy process, OpenMP's spinning
    threads made this file 4-25x slower (47 s instead of 8 s); with one thread it stays ~10 s."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def make_targets(n=N, k=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        xy = torch.rand(k, 2, generator=g) * torch.tensor([W - 40.0, H - 30.0])
        wh = 12 + torch.rand(k, 2, generator=g) * 20
        out.append(dict(boxes=torch.cat([xy, xy + wh], 1), labels=torch.randint(0, 10, (k,), generator=g)))
    out[-1] = dict(boxes=torch.zeros(0, 4), labels=torch.zeros(0, dtype=torch.long))  # a view without objects
    return out


def images(n=N):
    return normalize_images(torch.randint(0, 256, (n, 3, H, W), dtype=torch.uint8))


# ---------------------------------------------------------------- backbone


def test_backbone_levels_and_normalisation():
    bb = build_backbone(CFG)
    feats = bb(images())
    assert list(feats) == ["p2", "p3", "p4", "p5"] == [feature_name(s) for s in (4, 8, 16, 32)]
    assert dict(bb.strides) == {"p2": 4, "p3": 8, "p4": 16, "p5": 32}
    assert bb.channels() == dict.fromkeys(feats, 32)
    for name, f in feats.items():
        assert f.shape == (N, 32, H // bb.strides[name], W // bb.strides[name])
    assert list(ImageBackbone("resnet18", 16, strides=(8, 16))(images(1))) == ["p3", "p4"]
    five = ImageBackbone("resnet18", 16, strides=(4, 8, 16, 32, 64))(images(1))  # mmdetection's FPN, num_outs=5
    assert list(five) == ["p2", "p3", "p4", "p5", "p6"] and five["p6"].shape[-2:] == (H // 64, W // 64)
    torch.testing.assert_close(five["p6"], five["p5"][..., ::2, ::2])  # max-pool of kernel 1, stride 2
    with pytest.raises(ConfigError, match="64 needs 32"):
        ImageBackbone("resnet18", 16, strides=(8, 16, 64))

    x = torch.tensor([0.485, 0.456, 0.406]).mul(255).round().to(torch.uint8).view(3, 1, 1).expand(3, 2, 2)
    assert normalize_images(x).abs().max() < 0.01
    assert normalize_images(torch.full((2, 3, 4, 4), 255, dtype=torch.uint8)).dtype == torch.float32


def test_frozen_stages_and_frozen_bn():
    bb = ImageBackbone("resnet18", 32, frozen_stages=2, frozen_bn=False)
    frozen = {n.split(".")[1] for n, p in bb.named_parameters() if not p.requires_grad}
    assert frozen == {"conv1", "bn1", "layer1", "layer2"}
    assert all(p.requires_grad for p in bb.fpn.parameters())
    bb.train()
    assert not bb.body.bn1.training and not bb.body.layer2[0].bn1.training and bb.body.layer3[0].bn1.training
    assert all(p.requires_grad for p in ImageBackbone("resnet18", 32, frozen_stages=0).parameters())

    bb = ImageBackbone("resnet18", 32, frozen_stages=0, frozen_bn=True).train()
    bns = [m for m in bb.body.modules() if "BatchNorm" in type(m).__name__]
    assert bns and all(isinstance(m, FrozenBatchNorm2d) for m in bns)
    before = {k: v.clone() for k, v in bb.body.state_dict().items()}
    bb(images(2))["p5"].sum().backward()
    assert all(torch.equal(before[k], v) for k, v in bb.body.state_dict().items())


def test_pretrained_loading(tmp_path):
    resnet = torchvision.models.resnet18(weights=None)
    torch.save(resnet.state_dict(), tmp_path / "tv.pth")  # torchvision layout, with fc.*
    bb = ImageBackbone("resnet18", 32, frozen_bn=True, pretrained=str(tmp_path / "tv.pth"))
    assert torch.equal(bb.body.layer3[1].conv2.weight, resnet.layer3[1].conv2.weight)
    assert torch.equal(bb.body.layer2[0].bn1.running_var, resnet.layer2[0].bn1.running_var)

    mmdet = {"meta": {}, "state_dict": {"backbone." + k: v for k, v in resnet.state_dict().items()}}
    torch.save(mmdet, tmp_path / "mmdet.pth")
    bb2 = ImageBackbone("resnet18", 32, frozen_bn=False, pretrained=str(tmp_path / "mmdet.pth"))
    assert torch.equal(bb2.body.conv1.weight, resnet.conv1.weight)

    torch.save(bb.state_dict(), tmp_path / "whole.pth")  # a whole backbone, FPN included
    bb3 = ImageBackbone("resnet18", 32, pretrained=str(tmp_path / "whole.pth")).eval()
    x = images(1)
    assert torch.equal(bb3(x)["p4"], bb.eval()(x)["p4"])

    with pytest.raises(CheckpointError, match="missing.pth"):
        ImageBackbone("resnet18", 32, pretrained=str(tmp_path / "missing.pth"))
    (tmp_path / "corrupt.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt.pth: not a readable weights file") as e:
        ImageBackbone("resnet18", 32, pretrained=str(tmp_path / "corrupt.pth"))
    assert "\n" not in str(e.value)  # one line, not torch's weights_only essay
    torch.save({"net": torch.nn.Linear(2, 2)}, tmp_path / "pickled.pth")  # a module, not plain tensors
    with pytest.raises(CheckpointError, match="pickled.pth: not a readable weights file") as e:
        ImageBackbone("resnet18", 32, pretrained=str(tmp_path / "pickled.pth"))
    assert "\n" not in str(e.value)
    torch.save(torchvision.models.resnet50(weights=None).state_dict(), tmp_path / "r50.pth")
    with pytest.raises(CheckpointError, match="shape mismatch"):
        ImageBackbone("resnet18", 32, pretrained=str(tmp_path / "r50.pth"))
    bad = dict(resnet.state_dict())
    del bad["layer4.1.conv2.weight"]
    torch.save(bad, tmp_path / "partial.pth")
    with pytest.raises(CheckpointError, match="missing 1 keys"):
        ImageBackbone("resnet18", 32, pretrained=str(tmp_path / "partial.pth"))


# ---------------------------------------------------------------- detectors


@pytest.mark.parametrize("kind", ["faster_rcnn", "faster_rcnn-paper-levels", "yolox", "oracle"])
def test_detector_train_and_eval(kind):
    cfg = replace(CFG, detector=kind.split("-")[0])
    strides = (4, 8, 16, 32)
    if kind == "faster_rcnn-paper-levels":  # the paper's: the RPN on p2-p6, RoIAlign on p2-p5
        cfg, strides = replace(cfg, detector_strides=(4, 8, 16, 32, 64), rpn_anchor_scales=(8,)), (4, 8, 16, 32, 64)
    bb, det = build_backbone(cfg, strides), build_detector2d(cfg, 10, (W, H))
    targets = make_targets()
    bb.train(), det.train()
    feats = bb(images())
    dets, losses = det(feats, (W, H), targets)
    assert len(dets) == N
    if kind == "oracle":
        assert losses == {} and not list(det.parameters())
    else:
        assert {"loss_cls2d", "loss_reg2d"} <= set(losses)
        assert all(k.startswith("loss_") and k.endswith("2d") and torch.isfinite(v) for k, v in losses.items())
        sum(losses.values()).backward()
        for p in (bb.body.layer4[1].conv2.weight, bb.fpn.layer_blocks[1][0].weight):
            assert p.grad is not None and p.grad.abs().sum() > 0
    assert all(not d["boxes"].requires_grad for d in dets)

    bb.eval(), det.eval()
    with torch.no_grad():
        dets, losses = det(bb(images()), (W, H), targets if kind == "oracle" else None)
    assert len(dets) == N and losses == {}
    for d in dets:
        assert d["boxes"].shape == (len(d["scores"]), 4) and d["labels"].shape == d["scores"].shape
        assert d["labels"].dtype == torch.int64 and ((d["labels"] >= 0) & (d["labels"] < 10)).all()
        assert (d["boxes"][:, 2:] >= d["boxes"][:, :2]).all() and (d["boxes"][:, 2] <= W).all()
    if kind != "oracle":  # score threshold 0: an untrained detector still emits boxes
        assert sum(len(d["boxes"]) for d in dets) > 0


def test_oracle_jitter_drop_and_determinism():
    targets = make_targets()
    exact, _ = OracleDetector(10, jitter=0.0, drop=0.0).eval()(None, (W, H), targets)
    for d, t in zip(exact, targets):
        assert torch.equal(d["boxes"], t["boxes"]) and torch.equal(d["labels"], t["labels"])
        assert (d["scores"] == 1).all()
    gone, _ = OracleDetector(10, jitter=0.0, drop=1.0)(None, (W, H), targets)
    assert all(len(d["boxes"]) == 0 for d in gone)

    oracle = OracleDetector(10, jitter=0.1, drop=0.3)
    a, _ = oracle(None, (W, H), targets, seed=7)
    b, _ = oracle(None, (W, H), targets, seed=7)
    c, _ = oracle(None, (W, H), targets, seed=8)
    assert all(torch.equal(x["boxes"], y["boxes"]) for x, y in zip(a, b))
    assert not all(x["boxes"].shape == y["boxes"].shape and torch.equal(x["boxes"], y["boxes"]) for x, y in zip(a, c))
    jittered, _ = OracleDetector(10, jitter=0.1, drop=0.0)(None, (W, H), targets, seed=0)
    err = torch.cat([(d["boxes"] - t["boxes"]).abs().flatten() for d, t in zip(jittered, targets)])
    assert 0 < err.mean() < 5  # ~0.1 x (12..32 px) per coordinate
    with pytest.raises(DataError, match="oracle"):
        oracle(None, (W, H), None)


# ---------------------------------------------------------------- proposals


def test_select_proposals_rules():
    cfg = replace(
        CFG,
        proposal_score_thr=0.1,
        proposal_nms_iou=0.5,
        max_proposals_per_view=3,
        min_proposal_size=8.0,
        gt_complement_iou=0.4,
    )
    boxes = torch.tensor(
        [
            [0, 0, 20, 20],
            [1, 1, 21, 21],  # overlap (IoU ~0.82): the lower score is suppressed
            [40, 0, 60, 20],
            [70, 0, 90, 20],  # kept
            [100, 0, 105, 30],  # too narrow (5 px)
            [0, 30, 20, 50],  # score below threshold
            [100, 30, 120, 50],
        ],
        dtype=torch.float,
        requires_grad=True,
    )
    scores = torch.tensor([0.9, 0.8, 0.7, 0.6, 0.95, 0.05, 0.5])
    det = [dict(boxes=boxes * 1, scores=scores, labels=torch.arange(7))]
    out = select_proposals(det, None, cfg)[0]
    # Survivors of threshold, size and NMS: 0, 2, 3, 6 (by score); the cap keeps the best three.
    assert torch.equal(out["labels"], torch.tensor([0, 2, 3]))
    assert torch.equal(out["scores"], torch.tensor([0.9, 0.7, 0.6]))
    assert not out["is_gt"].any() and not out["boxes"].requires_grad

    gt = dict(
        boxes=torch.tensor(
            [
                [0, 0, 20, 21],  # IoU 0.95 with a kept detection: not added
                [100, 30, 120, 50],  # matched only a capped detection: added
                [40, 0, 60, 40],  # IoU 0.5 >= 0.4: not added
                [40, 0, 60, 60],  # IoU 0.33 < 0.4: added
                [0, 60, 4, 64],
            ]
        ),  # unmatched but under the min size: not added
        labels=torch.tensor([1, 2, 3, 4, 5]),
    )
    out = select_proposals(det, [gt], cfg)[0]
    assert torch.equal(out["is_gt"], torch.tensor([False, False, False, True, True]))
    assert torch.equal(out["boxes"][3:], gt["boxes"][[1, 3]]) and torch.equal(out["labels"][3:], torch.tensor([2, 4]))
    assert (out["scores"][3:] == 1).all()

    empty = [dict(boxes=torch.zeros(0, 4), scores=torch.zeros(0), labels=torch.zeros(0, dtype=torch.long))]
    out = select_proposals(empty, [gt], cfg)[0]
    assert out["is_gt"].all() and len(out["boxes"]) == 4
    assert len(select_proposals(empty, None, cfg)[0]["boxes"]) == 0


# ---------------------------------------------------------------- overfitting


def test_faster_rcnn_overfits_one_image():
    cfg = replace(CFG, detector="faster_rcnn", frozen_stages=0)
    bb, det = build_backbone(cfg, strides=(8, 16, 32)), build_detector2d(cfg, 10, (W, H))
    img = torch.full((1, 3, H, W), 40, dtype=torch.uint8)
    img[:, 0, 10:40, 10:50] = 250
    img[:, 1, 20:56, 70:100] = 250
    targets = [dict(boxes=torch.tensor([[10.0, 10, 50, 40], [70, 20, 100, 56]]), labels=torch.tensor([3, 7]))]
    x = normalize_images(img)
    params = list(bb.parameters()) + list(det.parameters())
    opt = torch.optim.AdamW([p for p in params if p.requires_grad], lr=3e-4)
    bb.train(), det.train()
    history = []
    for _ in range(30):
        _, losses = det(bb(x), (W, H), targets)
        loss = sum(losses.values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(loss.item())
    assert sum(history[-5:]) / 5 < 0.5 * sum(history[:3]) / 3, history


def test_bf16_image_stage_returns_float32_close_to_float32():
    torch.manual_seed(0)
    fp32 = ImageBackbone("resnet18", 16, strides=(8, 16), frozen_stages=0, frozen_bn=False).eval()
    bf16 = ImageBackbone("resnet18", 16, strides=(8, 16), frozen_stages=0, frozen_bn=False, bf16=True).eval()
    bf16.load_state_dict(fp32.state_dict())
    x = images(2)
    with torch.no_grad():
        a, b = fp32(x), bf16(x)
    for name in a:
        assert b[name].dtype == torch.float32 and b[name].is_contiguous()
        rel = (a[name] - b[name]).norm() / a[name].norm()
        assert 0 < rel < 0.05, (name, rel)  # bf16 did run (not bit-equal) and stays close
    bf16.train()
    sum(o.mean() for o in bf16(x).values()).backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in bf16.parameters() if p.requires_grad)
