"""The assembled model: one forward + backward for every value of every ablation axis (tiny, CPU),
gradients where the paper's design says they flow, and a tiny model overfitting synthetic samples."""

import functools
import math

import pytest
import torch

from smv2d.ablation.ladder import OFF
from smv2d.config import PRESETS, apply_overrides, set_fields
from smv2d.data.loader import TorchDataset, collate
from smv2d.data.nuscenes_dataset import NuScenesDataset
from smv2d.data.synth.nuscenes_writer import VERSION
from smv2d.errors import ConfigError
from smv2d.model.build import build_model

TINY = [
    "model.detector=oracle",
    "model.fpn_channels=32",
    "model.embed_dims=32",
    "model.num_heads=2",
    "model.ffn_dims=64",
    "model.decoder_layers=1",
    "model.pe_depth_bins=8",
    "data.image_size=128x64",
    "model.max_proposals_per_view=10",
    "model.num_fixed_queries=30",
    *(f"{k}={v}" for k, v in OFF.items()),
]  # our stereo switches off: each is one axis value below

AXES = [
    *[("model.query", v) for v in ("fixed", "mono", "stereo", "mixed")],
    *[("model.num_fixed_queries", v) for v in (300, 900, 1500)],
    *[("model.fusion", v) for v in ("avg", "attn", "statistic")],
    *[("model.matching", v) for v in ("appearance", "motion2d", "motion3d")],
    *[("model.stereo_region", v) for v in ("center", "roi")],
    *[("model.detector", v) for v in ("faster_rcnn", "yolox", "oracle")],
    *[("data.image_size", v) for v in ((704, 256), (1600, 640))],
    *[("model.decoder_frames", v) for v in ("S", "T")],
    *[("model.backbone", v) for v in ("resnet18", "resnet34", "resnet50", "resnet101")],
    *[("model.stereo_depths", v) for v in (4, 16)],
    *[("model.stereo_alpha", v) for v in (1.1, 1.5)],
    *[("model.sinkhorn_iters", v) for v in (5, 100)],
    *[("model.stereo_regularizer", v) for v in ("cnn3d", "mlp")],
    *[("model.detach_matching", v) for v in (False, True)],
    *[("model.sinkhorn_mode", v) for v in ("entropic", "released")],
    *[("model.stereo_depth_readout", v) for v in ("argmax", "expectation")],
    *[("model.stereo_prior", v) for v in ("weighted", "topk", "argmax")],
    *[("model.gate_clamp", v) for v in (False, True)],
    *[("model.prior_validity", v) for v in (False, True)],
    # ours, beyond the paper
    ("model.matching_loss_weight", 1.0),
    ("model.stereo_depth_loss_weight", 1.0),
    ("model.motion_compensation", True),
    ("model.stereo_min_window", 4.0),
    ("model.stereo_sweep", False),
    ("model.stereo_lift", "mono"),
    ("model.oracle_matching", True),
    ("model.oracle_prior_noise", 0.1),
    ("model.stereo_pixels", True),
    ("model.matching_position", True),
    ("model.gate_loss_weight", 1.0),
    ("model.stereo_roi_pooling", True),
    ("model.stereo_window", "prior+mono"),
    ("model.gate_stereo_confidence", True),
    ("model.matching_distance", True),
    ("model.stereo_cosine_cost", True),
    ("model.stereo_zncc_logits", True),
    ("model.gate_motion", True),
    ("model.track_velocity", True),
    ("model.motion_velocity", "track"),
    ("model.motion_velocity", "oracle"),
    ("model.heading_flip", True),
    ("model.allocentric_yaw", True),
    ("model.roi_heading_loss_weight", 1.0),
    ("model.moving_head_loss_weight", 1.0),
    ("model.stereo_static_only", True),
    ("model.stereo_prior_weight", 50.0),
    ("model.oracle_moving", True),
    ("model.moving_head_roi_features", True),
    ("model.stereo_isolated", True),
    ("model.moving_threshold", 0.3),
    ("model.moving_head_sweep", True),
]


def tiny_config(**overrides):
    cfg = apply_overrides(PRESETS["synth-cpu"], TINY)
    return set_fields(cfg, overrides) if overrides else cfg


@pytest.fixture(scope="module")
def source(nuscenes_world):
    return NuScenesDataset(nuscenes_world, VERSION, "synth_train")


@functools.lru_cache(maxsize=4)
def _batches(root, size):
    ds = TorchDataset(NuScenesDataset(root, VERSION, "synth_train"), size)
    return collate([ds[0]]), collate([ds[1]])


def grad_norm(module):
    return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)


def two_frames(model, batches):
    """Frame 0 fills the memory (no grad, as pair mode); frame 1 trains with it."""
    with torch.no_grad():
        memory = model(batches[0], None, compute_loss=False)["memory"]
    out = model(batches[1], memory)
    out["losses"]["loss"].backward()
    return out


@pytest.mark.parametrize("key, value", AXES, ids=[f"{k}={v}" for k, v in AXES])
def test_every_axis_value_trains_one_step(key, value, source):
    torch.manual_seed(0)
    needs = {
        "model.motion_velocity": {"model.motion_compensation": True},  # read by the compensation only
        **{
            k: {"model.moving_head_loss_weight": 1.0}  # the moving head's own switches
            for k in (
                "model.stereo_static_only",
                "model.oracle_moving",
                "model.moving_head_roi_features",
                "model.moving_head_sweep",
            )
        },
        "model.moving_threshold": {"model.moving_head_loss_weight": 1.0, "model.stereo_static_only": True},
        "model.stereo_isolated": {"model.gate_loss_weight": 1.0},
    }.get(key, {})
    cfg = tiny_config(**{key: value, **needs})
    if key == "model.detector" and value != "oracle":
        cfg = set_fields(cfg, {"model.proposal_score_thr": 0.0})  # untrained detectors score low
    model = build_model(cfg).train()
    out = two_frames(model, _batches(str(source.dataroot), cfg.data.image_size))
    loss = out["losses"]["loss"]
    assert math.isfinite(loss.item()) and loss.item() > 0
    m = cfg.model
    assert grad_norm(model.decoder) > 0 and grad_norm(model.head) > 0
    if m.query in ("stereo", "mixed"):
        assert "A" in out["aux"][0], "frame 1 must see the memory of frame 0"
        history = out["aux"][0]["history"]
        if not m.prior_validity or m.oracle_matching:  # the literal eq. 20 / a perfect match: history exists
            assert history.any()
        if history.any():  # an untrained MASM leaves most rows on the dummy: no history, no stereo gradient
            assert grad_norm(model.rtsm) > 0
        matching = grad_norm(model.masm.proj_history) + grad_norm(model.masm.proj_current)
        matching += float(model.masm.dustbin.grad.abs()) if model.masm.dustbin.grad is not None else 0.0
        if m.oracle_matching:
            assert matching == 0, "the oracle replaces MASM"
        elif m.detach_matching and m.matching_loss_weight == 0:
            assert matching == 0, "the released switch detaches the matching: no parameter of it gets a gradient"
        elif history.any() or m.matching_loss_weight > 0:
            assert matching > 0
    if m.matching_loss_weight > 0 and m.query in ("stereo", "mixed") and not m.oracle_matching:
        assert out["losses"]["loss_match"] > 0
    if m.stereo_depth_loss_weight > 0:
        assert "loss_stereo_depth" in out["losses"]
    if m.gate_loss_weight > 0:
        assert "loss_gate" in out["losses"]
    if m.roi_heading_loss_weight > 0:
        assert out["losses"]["loss_roi_heading"] > 0 and grad_norm(model.roi_heading) > 0
        assert grad_norm(model.backbone) > 0, "the RoI heading trains the image stage"
    if m.moving_head_loss_weight > 0:
        assert "moving_prob" in out["aux"][0]
        if m.oracle_moving:  # the GT replaces the head's call where the RoI has a GT box
            aux = out["aux"][0]
            assert ((aux["moving_prob"] > 0.5) | (aux["moving_prob"] < 0.5)).all() and grad_norm(model.moving_head) == 0
        else:
            assert out["losses"]["loss_moving"] > 0 and grad_norm(model.moving_head) > 0
        if m.moving_head_roi_features:
            assert grad_norm(model.moving_head.roi_branch) > 0 and grad_norm(model.backbone) > 0
    if m.stereo_static_only:
        aux = out["aux"][0]
        assert not (aux["history"] & (aux["moving_prob"] > 0.5)).any(), "the RoIs called moving keep the mono prior"
    if m.query == "mixed" and m.fusion != "avg" and out["aux"][0]["history"].any():
        assert grad_norm(model.gate) > 0
    if m.query == "mono":
        assert grad_norm(model.rtsm) == 0
    if m.detector != "oracle":
        aux = out["aux"][0]
        assert len(aux["boxes"]) > 0
        assert any(k.endswith("2d") for k in out["losses"]) and grad_norm(model.detector2d) > 0


@pytest.mark.parametrize("detector", ["faster_rcnn", "yolox"])
def test_real_detectors_feed_their_own_proposals_to_the_3d_stage(detector, source):
    torch.manual_seed(0)
    cfg = tiny_config(**{"model.detector": detector, "model.proposal_score_thr": 0.0})
    model = build_model(cfg).eval()
    with torch.no_grad():
        out = model(_batches(str(source.dataroot), cfg.data.image_size)[0], None)
    assert len(out["aux"][0]["boxes"]) > 0  # no GT complement at inference: these are the detector's
    assert len(out["detections"][0]) > 0


@pytest.mark.parametrize("query", ["mono", "mixed"])
def test_a_frame_without_any_proposal_gives_no_detections(query, source):
    """An untrained detector may find nothing: the 3D stage must pass an empty frame through, memory included."""
    torch.manual_seed(0)
    cfg = tiny_config(**{"model.detector": "yolox", "model.proposal_score_thr": 1.0, "model.query": query})
    model = build_model(cfg).eval()
    b0, b1 = _batches(str(source.dataroot), cfg.data.image_size)
    with torch.no_grad():
        out0 = model(b0, None)
        out1 = model(b1, out0["memory"])
    assert len(out0["aux"][0]["boxes"]) == 0 and len(out1["detections"][0]) == 0
    assert len(out1["memory"][0]) == 0


def test_inference_returns_at_most_max_boxes_and_a_memory(source):
    torch.manual_seed(0)
    cfg = tiny_config(**{"model.max_boxes_per_sample": 25})
    model = build_model(cfg).eval()
    b0, b1 = _batches(str(source.dataroot), cfg.data.image_size)
    with torch.no_grad():
        out0 = model(b0, None)
        out1 = model(b1, out0["memory"])
    det = out1["detections"][0]
    assert 0 < len(det) <= 25 and (det.scores[:-1] >= det.scores[1:]).all()
    assert len(out0["memory"][0]) == len(out0["aux"][0]["boxes"])
    assert out1["losses"] == {}
    # a new scene resets the memory: frame 1 of another scene does not use it
    other = dict(out0["memory"][0].__dict__, scene="another-scene")
    out2 = model(b1, [type(out0["memory"][0])(**other)])
    assert "A" not in out2["aux"][0]


def _second_frame(source, **overrides):
    """A seeded tiny model with ``overrides`` and its training forward on frame 1 with frame 0's memory
    (no backward: each test backpropagates the loss it is about)."""
    torch.manual_seed(0)
    cfg = tiny_config(**overrides)
    model = build_model(cfg).train()
    b0, b1 = _batches(str(source.dataroot), cfg.data.image_size)
    with torch.no_grad():
        memory = model(b0, None, compute_loss=False)["memory"]
    return model, model(b1, memory)


def test_detached_matching_trained_by_its_own_loss_only(source):
    """detach_matching + the matching loss (ours): the matching learns from the NLL alone; the detection
    losses reach none of its parameters."""
    model, out = _second_frame(source, **{"model.detach_matching": True, "model.matching_loss_weight": 1.0})
    (out["losses"]["loss"] - out["losses"]["loss_match"]).backward(retain_graph=True)
    assert grad_norm(model.masm.proj_history) + grad_norm(model.masm.proj_current) == 0
    assert model.masm.dustbin.grad is None or float(model.masm.dustbin.grad.abs()) == 0
    out["losses"]["loss_match"].backward()
    assert grad_norm(model.masm.proj_history) + grad_norm(model.masm.proj_current) > 0


def test_the_stereo_depth_loss_trains_the_cost_volume(source):
    """With a correct history (oracle matching), the direct depth loss (ours) is positive and reaches the
    cost-volume regulariser."""
    model, out = _second_frame(source, **{"model.oracle_matching": True, "model.stereo_depth_loss_weight": 1.0})
    assert out["aux"][0]["history"].any() and out["losses"]["loss_stereo_depth"] > 0
    out["losses"]["loss_stereo_depth"].backward()
    assert grad_norm(model.rtsm.regularizer) > 0


def test_the_gate_loss_trains_the_gate_towards_the_closer_prior(source):
    """gate_loss_weight (ours): with a history (oracle matching), the BCE on c is positive, reaches the gate's
    MLP only through c, and its target is 'the stereo depth is closer to the GT depth than the mono prior's'."""
    model, out = _second_frame(source, **{"model.oracle_matching": True, "model.gate_loss_weight": 1.0})
    loss = out["losses"]["loss_gate"]
    assert out["aux"][0]["history"].any() and loss > 0
    loss.backward()
    assert grad_norm(model.gate.mlp) > 0 and grad_norm(model.decoder) == 0 and grad_norm(model.head) == 0


def test_an_isolated_stereo_branch_trains_on_its_own_losses_and_leaves_the_image_stage_to_detection(source):
    """stereo_isolated (ours): the branch's losses reach no parameter of the image stage or the mono generator;
    the detection loss reaches the mono generator but not the gate; the reference keeps eq. 16's value."""
    stereo = {
        "model.oracle_matching": True,
        "model.gate_loss_weight": 1.0,
        "model.stereo_depth_loss_weight": 1.0,
        "model.matching_loss_weight": 1.0,
        "model.stereo_pixels": True,
    }
    model, out = _second_frame(source, **stereo, **{"model.stereo_isolated": True})
    _, end_to_end = _second_frame(source, **stereo)
    assert torch.equal(out["aux"][0]["reference"], end_to_end["aux"][0]["reference"])
    losses = out["losses"]
    assert out["aux"][0]["history"].any() and losses["loss_gate"] > 0
    (losses["loss_gate"] + losses["loss_stereo_depth"]).backward(retain_graph=True)
    assert grad_norm(model.gate.mlp) > 0
    assert grad_norm(model.backbone) == 0 and grad_norm(model.mono_generator) == 0
    model.zero_grad(set_to_none=True)
    (losses["loss"] - losses["loss_gate"] - losses["loss_stereo_depth"]).backward()
    assert grad_norm(model.mono_generator) > 0 and grad_norm(model.backbone) > 0 and grad_norm(model.gate) == 0


def test_the_moving_threshold_decides_which_rois_keep_the_sweep(source):
    """moving_threshold (ours, with stereo_static_only): a RoI keeps its history where the moving head's probability
    is at most the threshold, so a higher threshold keeps a superset; 0.5 is the head's logit sign."""
    base = {"model.oracle_matching": True, "model.moving_head_loss_weight": 1.0, "model.stereo_static_only": True}
    kept = {}
    for t in (0.01, 0.5, 0.99):
        model, out = _second_frame(source, **base, **{"model.moving_threshold": t})
        kept[t], prob = out["aux"][0]["history"], out["aux"][0]["moving_prob"]
    _, free = _second_frame(source, **{k: v for k, v in base.items() if k != "model.stereo_static_only"})
    has = free["aux"][0]["history"]
    assert torch.equal(kept[0.5], has & (prob <= 0.5)) and torch.equal(kept[0.99], has & (prob <= 0.99))
    assert (kept[0.01] <= kept[0.5]).all() and (kept[0.5] <= kept[0.99]).all() and kept[0.99].sum() > kept[0.01].sum()


def test_pair_mode_runs_the_previous_frame_without_gradients(source):
    torch.manual_seed(0)
    cfg = tiny_config(**{"model.oracle_matching": True})  # a correct history, so the stereo branch is used
    model = build_model(cfg).train()
    ds = TorchDataset(source, cfg.data.image_size, previous_images=True)
    batch = collate([ds[1], ds[0]])  # sample 0 starts its scene: no previous frame
    memory = model.memory_from_previous(batch)
    assert memory[1] is None and len(memory[0]) > 0 and not memory[0].features.requires_grad
    out = model(batch, memory)
    out["losses"]["loss"].backward()
    assert "A" in out["aux"][0] and "A" not in out["aux"][1]
    assert grad_norm(model.rtsm) > 0


def test_pair_mode_can_run_the_previous_frame_with_its_own_history(source):
    """train.previous_history (ours): the previous frame reads the memory of the frame before it, as when
    streaming, so the memory it leaves differs from a history-free pass."""
    torch.manual_seed(0)
    model = build_model(
        tiny_config(
            **{
                "model.oracle_matching": True,
                "model.dropout": 0.0,
                "model.oracle_jitter": 0.0,
                "model.oracle_drop": 0.0,
            }
        )
    ).eval()
    size = (128, 64)
    plain = TorchDataset(source, size, previous_images=True)
    chained = TorchDataset(source, size, previous_images=True, previous_history=True)
    k = next(i for i in range(len(source)) if source[i].index_in_scene >= 2)
    assert chained[k]["previous"]["previous"] is not None and "previous" not in plain[k]["previous"]
    with torch.no_grad():
        m_plain = model.memory_from_previous(collate([plain[k]]))[0]
        m_chained = model.memory_from_previous(collate([chained[k]]))[0]
    assert len(m_plain) == len(m_chained) and not torch.allclose(m_plain.centers, m_chained.centers)
    assert model.memory_from_previous(collate([chained[k - 1]]))[0] is not None  # index 1: no t-2, still runs


def test_the_backbone_builds_only_the_fpn_levels_asked_for(source):
    """With the oracle detector the 3D stage's level suffices: (8, 16) builds no ResNet stage 4 and no p5."""
    model = build_model(tiny_config(**{"model.fpn_strides": (8, 16)}))
    assert not any(name.startswith("body.layer4") for name, _ in model.backbone.named_parameters())
    b0, _ = _batches(str(source.dataroot), (128, 64))
    out = model(b0, None)
    assert list(model.backbone(torch.zeros(1, 3, 64, 128))) == ["p3", "p4"]
    out["losses"]["loss"].backward()
    assert math.isfinite(out["losses"]["loss"].item()) and grad_norm(model.backbone.body.layer3) > 0
    frcnn = build_model(tiny_config(**{"model.fpn_strides": (8, 16), "model.detector": "faster_rcnn"}))
    assert list(frcnn.backbone.strides.values()) == [8, 16, 32]  # the detector's own levels are always built


def test_a_tiny_model_overfits_synthetic_samples(source):
    """Frame 0 gives the memory, frame 1 is trained with it (the stereo branch active): the total loss
    (2 decoder layers, oracle proposals, frozen random trunk) falls at least 10x."""
    torch.manual_seed(0)
    steps = 350  # the loss falls ~40x by then (10x asserted)
    cfg = tiny_config(
        **{
            "model.decoder_layers": 2,
            "model.oracle_jitter": 0.0,
            "model.oracle_drop": 0.0,
            "model.dropout": 0.0,
            "model.frozen_stages": 4,
            "model.frozen_bn": True,
        }
    )
    model = build_model(cfg).train()
    b0, b1 = _batches(str(source.dataroot), cfg.data.image_size)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3, weight_decay=0.0)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    losses = []
    for _ in range(steps):
        with torch.no_grad():
            memory = model(b0, None, compute_loss=False)["memory"]
        loss = model(b1, memory)["losses"]["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
        losses.append(loss.item())
    assert losses[-1] <= losses[0] / 10, (losses[0], losses[-1])


@pytest.mark.parametrize("detector", ["faster_rcnn", "yolox"])
def test_the_cpu_preset_with_its_stereo_switches_trains_a_real_detector(detector, source):
    """synth-cpu as shipped (our switches on) with --set model.detector=...: one step trains the 2D and 3D stages."""
    torch.manual_seed(0)
    cfg = set_fields(
        apply_overrides(PRESETS["synth-cpu"], TINY[: -len(OFF)]),
        {"model.detector": detector, "model.proposal_score_thr": 0.0},
    )
    model = build_model(cfg).train()
    out = two_frames(model, _batches(str(source.dataroot), cfg.data.image_size))
    assert math.isfinite(out["losses"]["loss"].item())
    assert grad_norm(model.decoder) > 0 and grad_norm(model.head) > 0 and grad_norm(model.detector2d) > 0


def test_the_full_image_zncc_trains_one_step_and_keeps_the_images_in_memory(source):
    torch.manual_seed(0)
    cfg = tiny_config(
        **{
            "model.stereo_pixels": True,
            "model.stereo_zncc_logits": True,
            "model.stereo_zncc_only": True,
            "model.stereo_zncc_image": 6,
            "model.oracle_matching": True,
        }
    )
    model = build_model(cfg).train()
    batches = _batches(str(source.dataroot), cfg.data.image_size)
    with torch.no_grad():
        memory = model(batches[0], None, compute_loss=False)["memory"]
    assert memory[0].images.dtype == torch.uint8 and memory[0].images.shape == batches[0]["current"]["images"][0].shape
    out = model(batches[1], memory)
    out["losses"]["loss"].backward()
    assert out["aux"][0]["history"].any()
    assert model.rtsm.zncc_temperature.grad is not None and float(model.rtsm.zncc_temperature.grad.abs()) > 0
    with pytest.raises(ConfigError, match="stereo_zncc_image.*needs model.stereo_pixels"):
        tiny_config(**{"model.stereo_zncc_image": 6})


@pytest.mark.parametrize("frames", ["S", "T"])
def test_the_decoder_projecting_once_computes_what_the_per_query_path_computes(frames, source):
    """model.decoder_project_once (K / V of every RoI token once, gathered per query) against the per-query
    nn.MultiheadAttention path: same outputs, same gradients, same parameters (S and T key sets)."""
    torch.manual_seed(0)
    cfg = tiny_config(**{"model.decoder_frames": frames})
    model = build_model(cfg).train()
    for m in model.modules():  # dropout off: both paths draw their masks differently
        if isinstance(m, torch.nn.Dropout):
            m.p = 0.0
        if isinstance(m, torch.nn.MultiheadAttention):
            m.dropout = 0.0
    b0, b1 = _batches(str(source.dataroot), cfg.data.image_size)
    with torch.no_grad():
        memory = model(b0, None, compute_loss=False)["memory"]
    outs, grads = [], []
    calls = int(model.detector2d.calls)
    for once in (True, False):
        for layer in model.decoder.layers:
            layer.project_once = once
        model.zero_grad()
        model.detector2d.calls.fill_(calls)  # the oracle's jitter is seeded by its call count: the same boxes
        out = model(b1, memory)
        out["losses"]["loss"].backward()
        outs.append(out)
        grads.append(model.decoder.layers[0].cross_attn.in_proj_weight.grad.clone())
    assert outs[0]["aux"][0]["reference"].shape[0] > 5
    torch.testing.assert_close(outs[0]["losses"]["loss"], outs[1]["losses"]["loss"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(outs[0]["detections"][0].centers, outs[1]["detections"][0].centers, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(grads[0], grads[1], atol=1e-5, rtol=1e-4)
    assert build_model(cfg).decoder.layers[0].project_once  # the default


def test_a_frozen_image_stage_gets_no_gradient_keeps_its_statistics_and_caches_its_features(source):
    """model.freeze_image_stage (ours): backbone + FPN stay as loaded (no gradient, BatchNorm statistics fixed even
    in train mode), the 3D stage trains; model.feature_cache_mb returns the features computing them again gives."""
    torch.manual_seed(0)
    cfg = tiny_config(**{"model.freeze_image_stage": True, "model.feature_cache_mb": 64, "model.frozen_bn": False})
    with pytest.warns(UserWarning, match="freeze_image_stage = true without model.pretrained"):
        model = build_model(cfg).train()
    batches = _batches(str(source.dataroot), cfg.data.image_size)
    before = {k: v.clone() for k, v in model.backbone.state_dict().items()}
    two_frames(model, batches)
    assert not model.backbone.training and model.decoder.training
    assert all(p.grad is None for p in model.backbone.parameters())
    assert grad_norm(model.decoder) > 0 and grad_norm(model.mono_generator) > 0
    assert all(torch.equal(before[k], v) for k, v in model.backbone.state_dict().items())  # running stats too
    assert (model.feature_cache.misses, model.feature_cache.hits) == (2, 0) and len(model.feature_cache.items) == 2
    cached = model.image_features(batches[1]["current"])
    assert model.feature_cache.hits == 1
    model.eval()
    fresh = model.image_features(batches[1]["current"])
    assert model.feature_cache.hits == 1 and len(model.feature_cache.items) == 2  # evaluation does not cache
    assert fresh.keys() == cached.keys() and all(torch.equal(fresh[k], cached[k]) for k in fresh)


def test_a_feature_store_on_disk_is_shared_by_runs_of_the_same_frozen_weights_and_inputs_only(source, tmp_path):
    """model.feature_cache_dir (ours): the first model writes each training sample's features, a second one with the
    same frozen weights reads them (the same loss as computing them); other weights or inputs get another folder,
    and evaluation computes its own."""
    torch.manual_seed(0)
    cfg = tiny_config(
        **{
            "model.freeze_image_stage": True,
            "model.frozen_bn": False,
            "model.feature_cache_dir": str(tmp_path / "features"),
        }
    )
    with pytest.warns(UserWarning, match="freeze_image_stage = true without model.pretrained"):
        first, second, other = (build_model(cfg).train() for _ in range(3))
        plain = build_model(set_fields(cfg, {"model.feature_cache_dir": ""})).train()
    second.load_state_dict(first.state_dict())
    plain.load_state_dict(first.state_dict())
    batches = _batches(str(source.dataroot), cfg.data.image_size)
    losses = []
    for model in (first, second, plain):
        torch.manual_seed(1)
        losses.append(two_frames(model, batches)["losses"]["loss"])
    assert (first.feature_store.misses, first.feature_store.hits) == (2, 0)
    assert (second.feature_store.misses, second.feature_store.hits) == (0, 2)
    assert plain.feature_store is None and torch.equal(losses[0], losses[1]) and torch.equal(losses[1], losses[2])
    folder = first.feature_store.folder
    assert second.feature_store.folder == folder and (folder / "identity.json").is_file()
    assert sorted(p.stem for p in folder.glob("*.pt")) == sorted(b["current"]["token"][0] for b in batches)
    assert other.feature_store.bind(other.backbone) != folder  # other weights
    from smv2d.model.build import feature_store

    smaller = set_fields(cfg, {"data.image_size": (cfg.data.image_size[0] - 32, cfg.data.image_size[1])})
    assert feature_store(smaller).bind(first.backbone) != folder  # other inputs
    second.eval()
    second.image_features(batches[1]["current"])
    assert second.feature_store.hits == 2  # evaluation does not read it (its FPS counts the image stage)
    with pytest.raises(ConfigError, match="model.feature_cache_dir.*needs model.freeze_image_stage"):
        tiny_config(**{"model.feature_cache_dir": str(tmp_path)})


def test_a_feature_cache_needs_a_frozen_image_stage():
    with pytest.raises(ConfigError, match="model.feature_cache_mb.*needs model.freeze_image_stage"):
        tiny_config(**{"model.feature_cache_mb": 64})


def test_fixed_query_anchors_start_uniform_over_the_whole_range():
    """Table IV's fixed rows (PETR): the initial reference points cover the normalised range on every axis, not
    the [0.5, 0.73] corner a sigmoid of rand() gives; the head decodes them across the point-cloud range."""
    from smv2d.model.queries import FixedQueries

    torch.manual_seed(0)
    queries = FixedQueries(900, 16)
    rois = {"features": torch.zeros(2, 16, 2, 2), "pos": torch.zeros(2, 16, 2, 2)}
    reference = queries(rois).reference
    assert reference.shape == (900, 3)
    for axis in range(3):
        values = reference[:, axis]
        assert values.min() < 0.05 and values.max() > 0.95, f"axis {axis}: {values.min():.3f}-{values.max():.3f}"
        # a uniform spread: each quarter of the range holds about a quarter of the anchors
        quarters = torch.histc(values, bins=4, min=0.0, max=1.0) / len(values)
        assert quarters.min() > 0.18, f"axis {axis}: quarters {quarters.tolist()}"
