import math

import numpy as np
import pytest
import torch

from smv2d.model.head import (
    BoxCoder,
    DetectionHead,
    DetectionLoss,
    HungarianAssigner,
    allocentric_to_ego_yaw,
    apply_heading_flip,
    inverse_sigmoid,
    postprocess,
)

PCR = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
NUM_CLASSES = 10


def make_gt(n=5, seed=0, valid=None):
    g = torch.Generator().manual_seed(seed)
    centers = torch.cat([torch.rand(n, 2, generator=g) * 80 - 40, torch.rand(n, 1, generator=g) * 4 - 3], 1)
    sizes = torch.rand(n, 3, generator=g) * 4 + 0.5
    yaws = torch.rand(n, generator=g) * 2 * math.pi - math.pi
    velocities = torch.randn(n, 2, generator=g) * 3
    labels = torch.arange(n) % NUM_CLASSES
    valid = torch.ones(n, dtype=torch.bool) if valid is None else torch.as_tensor(valid)
    return {
        "centers": centers,
        "sizes": sizes,
        "yaws": yaws,
        "velocities": velocities,
        "labels": labels,
        "valid": valid,
    }


def perfect_outputs(gt, num_queries=12, num_layers=2, matched=None):
    """Decoded boxes/logits where queries `matched[j]` predict GT j exactly and confidently."""
    coder = BoxCoder(PCR)
    code = coder.encode_gt(gt)
    matched = list(range(len(code))) if matched is None else matched
    boxes = torch.zeros(num_layers, num_queries, 10)
    boxes[..., 3] = 5.0  # background queries: far from any GT in the code space
    logits = torch.full((num_layers, num_queries, NUM_CLASSES), -12.0)
    for j, q in enumerate(matched):
        boxes[:, q] = code[j]
        logits[:, q, gt["labels"][j]] = 12.0
    return logits, boxes


def test_encode_decode_round_trip_zero_offsets():
    coder, gt = BoxCoder(PCR), make_gt(7)
    code = coder.encode_gt(gt)
    assert code.shape == (7, 10)
    reg = code.clone()
    reg[:, [0, 1, 4]] = 0.0  # zero offsets around reference points = normalised GT centres
    decoded = coder.decode(reg, coder.normalize_points(gt["centers"]))
    torch.testing.assert_close(decoded, code, atol=1e-4, rtol=1e-5)
    boxes = coder.to_boxes(decoded)
    torch.testing.assert_close(boxes["centers"], gt["centers"], atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(boxes["sizes"], gt["sizes"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(boxes["velocities"], gt["velocities"])
    dyaw = torch.atan2(torch.sin(boxes["yaws"] - gt["yaws"]), torch.cos(boxes["yaws"] - gt["yaws"]))
    assert dyaw.abs().max() < 1e-5


def test_decode_with_arbitrary_reference_points_and_logit_offsets():
    coder, gt = BoxCoder(PCR), make_gt(6, seed=1)
    code = coder.encode_gt(gt)
    ref = torch.rand(6, 3, generator=torch.Generator().manual_seed(3)) * 0.8 + 0.1
    reg = code.clone()
    reg[:, [0, 1, 4]] = inverse_sigmoid(coder.normalize_points(gt["centers"])) - inverse_sigmoid(ref)
    torch.testing.assert_close(coder.decode(reg, ref), code, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(coder.denormalize_points(coder.normalize_points(gt["centers"])), gt["centers"])


def test_inverse_sigmoid_is_finite_at_the_bounds():
    x = torch.tensor([0.0, 1e-9, 0.5, 1.0])
    y = inverse_sigmoid(x)
    assert torch.isfinite(y).all() and y[2] == 0


def test_hungarian_matches_the_obvious_pairs():
    coder, gt = BoxCoder(PCR), make_gt(3, seed=2)
    code = coder.encode_gt(gt)
    boxes = torch.zeros(6, 10)
    boxes[:, 3] = 4.0
    logits = torch.full((6, NUM_CLASSES), -5.0)
    for q, j in [(4, 0), (1, 1), (2, 2)]:
        boxes[q] = code[j] + 0.05
        logits[q, gt["labels"][j]] = 3.0
    q_idx, g_idx = HungarianAssigner().assign(logits, boxes, gt["labels"], code)
    assert dict(zip(g_idx.tolist(), q_idx.tolist())) == {0: 4, 1: 1, 2: 2}
    empty_q, empty_g = HungarianAssigner().assign(logits, boxes, gt["labels"][:0], code[:0])
    assert len(empty_q) == len(empty_g) == 0


def test_loss_is_small_for_perfect_predictions_and_grows_with_perturbation():
    gt = make_gt(5)
    loss_fn = DetectionLoss(NUM_CLASSES, point_cloud_range=PCR)
    logits, boxes = perfect_outputs(gt, matched=[7, 0, 3, 11, 5])
    out = loss_fn(logits, boxes, gt)
    assert set(out) >= {"loss_3d", "loss_cls3d", "loss_reg3d", "d0.loss_cls3d", "d1.loss_reg3d"}
    assert out["loss_reg3d"].item() == 0.0
    assert out["loss_cls3d"].item() < 1e-6
    torch.testing.assert_close(out["loss_3d"], out["loss_cls3d"] + out["loss_reg3d"])
    torch.testing.assert_close(out["loss_cls3d"], out["d0.loss_cls3d"] + out["d1.loss_cls3d"])

    perturbed = boxes.clone()
    perturbed[:, [7, 0, 3, 11, 5], :] += 0.3
    worse = loss_fn(logits, perturbed, gt)
    # 5 matches x (sum of code weights 13) x 0.3 / 5 GT = 3.9 per layer, x 0.025 x 2 layers
    assert worse["loss_reg3d"].item() == pytest.approx(0.025 * 2 * 13 * 0.3, rel=1e-4)
    assert worse["loss_3d"] > out["loss_3d"] + 0.1


def test_invalid_gt_are_not_targets():
    gt = make_gt(5, valid=[True, False, True, True, False])
    logits, boxes = perfect_outputs({k: v[gt["valid"]] for k, v in gt.items()}, matched=[2, 4, 6])
    out = DetectionLoss(NUM_CLASSES, point_cloud_range=PCR)(logits, boxes, gt)
    assert out["loss_reg3d"].item() == 0.0 and out["loss_cls3d"].item() < 1e-6


def test_gradients_flow_to_cls_and_reg():
    torch.manual_seed(0)
    head = DetectionHead(32, NUM_CLASSES, num_layers=2, point_cloud_range=PCR)
    feats = torch.randn(2, 8, 32)
    out = head(feats, torch.rand(8, 3))
    assert out.cls_logits.shape == (2, 8, NUM_CLASSES) and out.boxes.shape == out.reg.shape == (2, 8, 10)
    loss = DetectionLoss(NUM_CLASSES, point_cloud_range=PCR)(out.cls_logits, out.boxes, make_gt(3))["loss_3d"]
    loss.backward()
    for name, branches in (("cls", head.cls_branches), ("reg", head.reg_branches)):
        for b in branches:
            g = b[-1].weight.grad
            assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0, name


def test_heading_flip_targets_backwards_headings_and_turns_them_by_pi():
    """Ours (model.heading_flip): the target is 'the regressed heading is backwards'; the regression gets no
    gradient from it; at decoding a positive logit turns the heading by pi."""
    gt = make_gt(5)
    loss_fn = DetectionLoss(NUM_CLASSES, point_cloud_range=PCR)
    matched = [7, 0, 3, 11, 5]
    logits, boxes = perfect_outputs(gt, matched=matched)
    backwards = boxes.clone()
    backwards[:, [7, 0], 6:8] *= -1  # GT 0 and 1 regressed facing the other way (sin / cos negated)
    backwards.requires_grad_(True)
    right = torch.full((2, 12), -8.0)
    right[:, [7, 0]] = 8.0  # the classifier says exactly those two are backwards
    good = loss_fn(logits, backwards, gt, flip_logits=right)
    wrong = (-right).requires_grad_(True)
    bad = loss_fn(logits, backwards, gt, flip_logits=wrong)
    assert set(good) >= {"loss_flip3d", "d0.loss_flip3d", "d1.loss_flip3d"}
    assert good["loss_flip3d"].item() < 1e-3 < 1.0 < bad["loss_flip3d"].item()
    torch.testing.assert_close(good["loss_3d"], good["loss_cls3d"] + good["loss_reg3d"] + good["loss_flip3d"])
    assert "loss_flip3d" not in loss_fn(logits, boxes, gt)  # off: the paper's losses only
    bad["loss_flip3d"].backward()
    assert wrong.grad.abs().sum() > 0 and backwards.grad is None  # the regression is detached from this loss

    decoded = apply_heading_flip(backwards.detach()[-1], right[-1])
    yaws = BoxCoder.to_boxes(decoded[matched])["yaws"]
    torch.testing.assert_close(
        torch.remainder(yaws - gt["yaws"] + math.pi, 2 * math.pi) - math.pi, torch.zeros(5), atol=1e-5, rtol=0
    )
    last = boxes[-1]
    assert apply_heading_flip(last, None) is last
    head = DetectionHead(16, NUM_CLASSES, num_layers=2, heading_flip=True)
    out = head(torch.randn(2, 4, 16), torch.rand(4, 3))
    assert (
        out.flip_logits.shape == (2, 4)
        and DetectionHead(16, NUM_CLASSES, 2)(torch.randn(2, 4, 16), torch.rand(4, 3)).flip_logits is None
    )


def test_allocentric_yaw_adds_the_azimuth_of_the_box_centre():
    """Ours (model.allocentric_yaw): the regressed heading is relative to the ray to the box centre."""
    code = torch.zeros(4, 10)
    code[:, 0:2] = torch.tensor([[10.0, 0.0], [0.0, 10.0], [-10.0, 0.0], [5.0, -5.0]])  # azimuths 0, 90, 180, -45 deg
    alpha = torch.tensor([0.0, 0.0, math.pi / 2, 0.3])
    code[:, 6], code[:, 7] = alpha.sin(), alpha.cos()
    yaws = BoxCoder.to_boxes(allocentric_to_ego_yaw(code))["yaws"]
    expected = alpha + torch.tensor([0.0, math.pi / 2, math.pi, -math.pi / 4])
    torch.testing.assert_close(
        torch.remainder(yaws - expected + math.pi, 2 * math.pi) - math.pi, torch.zeros(4), atol=1e-5, rtol=0
    )
    head = DetectionHead(16, NUM_CLASSES, num_layers=2, allocentric_yaw=True)
    feats, ref = torch.randn(2, 4, 16), torch.rand(4, 3)
    out = head(feats, ref)
    torch.testing.assert_close(out.boxes[..., 6:8].norm(dim=-1), out.reg[..., 6:8].norm(dim=-1))  # a rotation
    torch.testing.assert_close(out.boxes[..., :6], head.coder.decode(out.reg, ref)[..., :6])


def test_head_bias_prior_and_shared_flag():
    head = DetectionHead(16, NUM_CLASSES, num_layers=3, share_layers=True)
    assert len(head.cls_branches) == len(head.reg_branches) == 1
    p = torch.sigmoid(head.cls_branches[0][-1].bias)
    torch.testing.assert_close(p, torch.full_like(p, 0.01))
    assert len(DetectionHead(16, NUM_CLASSES, num_layers=3).cls_branches) == 3
    with pytest.raises(ValueError):
        head(torch.randn(2, 4, 16), torch.rand(4, 3))


@pytest.mark.parametrize("num_gt,num_queries", [(0, 8), (3, 0), (0, 0)])
def test_zero_gt_or_zero_queries_is_finite(num_gt, num_queries):
    head = DetectionHead(16, NUM_CLASSES, num_layers=2, point_cloud_range=PCR)
    out = head(torch.randn(2, num_queries, 16, requires_grad=True), torch.rand(num_queries, 3))
    losses = DetectionLoss(NUM_CLASSES, point_cloud_range=PCR)(out.cls_logits, out.boxes, make_gt(num_gt))
    assert all(torch.isfinite(v) for v in losses.values())
    losses["loss_3d"].backward()
    assert all(torch.isfinite(p.grad).all() for p in head.parameters() if p.grad is not None)
    dets = postprocess(out.cls_logits[-1].detach(), out.boxes[-1].detach())
    assert len(dets) == min(300, num_queries * NUM_CLASSES)


def test_postprocess_top_k_sorted_with_classes_and_sizes():
    coder, gt = BoxCoder(PCR), make_gt(4, seed=5)
    code = coder.encode_gt(gt)
    boxes = torch.zeros(50, 10)
    boxes[:, 7] = 1.0
    boxes[:4] = code
    logits = torch.full((50, NUM_CLASSES), -6.0) + torch.linspace(0, 1, 50)[:, None]  # weak background
    for q in range(4):
        logits[q, gt["labels"][q]] = 4.0 - q
    dets = postprocess(logits, boxes, max_boxes=20)
    assert len(dets) == 20
    assert np.all(np.diff(dets.scores) <= 0)
    np.testing.assert_array_equal(dets.labels[:4], gt["labels"].numpy())
    np.testing.assert_allclose(dets.sizes[:4], gt["sizes"].numpy(), rtol=1e-5)
    np.testing.assert_allclose(dets.centers[:4], gt["centers"].numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(dets.velocities[:4], gt["velocities"].numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.cos(dets.yaws[:4] - gt["yaws"].numpy()), 1.0, atol=1e-6)
    assert dets.labels.dtype == np.int64 and dets.centers.shape == (20, 3)
    assert len(postprocess(logits, boxes, max_boxes=20, score_threshold=0.5)) == 4
    far = postprocess(logits, boxes, max_boxes=20, post_center_range=(-1, -1, -1, 1, 1, 1))
    assert np.all(np.abs(far.centers) <= 1)


@pytest.fixture
def one_thread():
    """Tiny ops: thread fan-out only costs time (and is slow on a loaded machine)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_tiny_head_overfits_five_boxes(one_thread):
    torch.manual_seed(0)
    gt = make_gt(5, seed=7)
    head = DetectionHead(32, NUM_CLASSES, num_layers=2, point_cloud_range=PCR)
    loss_fn = DetectionLoss(NUM_CLASSES, point_cloud_range=PCR)
    feats, ref = torch.randn(2, 16, 32), torch.rand(16, 3)
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    history = []
    for _ in range(300):
        out = head(feats, ref)
        loss = loss_fn(out.cls_logits, out.boxes, gt)["loss_3d"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(loss.item())
    assert history[-1] < history[0] / 10, (history[0], history[-1])
    dets = postprocess(out.cls_logits[-1].detach(), out.boxes[-1].detach(), max_boxes=5)
    assert sorted(dets.labels.tolist()) == sorted(gt["labels"].tolist())
