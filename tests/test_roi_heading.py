"""Ours (model.roi_heading_loss_weight): the allocentric target, the loss and the front / back resolution."""

import math

import torch

from smv2d.model.roi_heading import RoIHeading, heading_loss, ray_azimuth, resolve_direction


def _camera(x: float, y: float) -> torch.Tensor:
    T = torch.eye(4)
    T[0, 3], T[1, 3] = x, y
    return T


def test_loss_is_zero_for_the_true_allocentric_heading_and_two_for_the_reverse():
    cams = torch.stack([_camera(1.0, 0.0), _camera(0.0, 1.0)])
    centres = torch.tensor([[11.0, 10.0, 0.0], [-5.0, 6.0, 0.0]])
    yaws = torch.tensor([0.3, -2.0])
    alpha = yaws - ray_azimuth(centres, cams)
    assert torch.allclose(ray_azimuth(centres, cams), torch.tensor([math.pi / 4, math.atan2(5.0, -5.0)]))
    true = torch.stack([alpha.sin(), alpha.cos()], dim=-1)
    mask = torch.tensor([True, True])
    assert heading_loss(true, yaws, centres, cams, mask).item() < 1e-6
    assert abs(heading_loss(-true, yaws, centres, cams, mask).item() - 2.0) < 1e-5
    # masked rows (no GT, a symmetric class) do not count, and no row at all gives a zero with a graph
    assert (
        heading_loss(torch.stack([true[0], -true[1]]), yaws, centres, cams, torch.tensor([True, False])).item() < 1e-6
    )
    empty = heading_loss(true.requires_grad_(), yaws, centres, cams, torch.tensor([False, False]))
    assert empty.item() == 0.0 and empty.requires_grad


def test_resolve_direction_turns_only_the_headings_that_point_away_from_the_rois():
    cams = torch.stack([_camera(0.0, 0.0)] * 3)
    boxes = torch.zeros(3, 10)
    boxes[:, 0:2] = torch.tensor([[10.0, 0.0], [0.0, 10.0], [-10.0, -10.0]])
    yaw_true = torch.tensor([0.5, 2.0, -1.0])
    alpha = yaw_true - ray_azimuth(boxes, cams)
    pred = torch.stack([alpha.sin(), alpha.cos()], dim=-1)
    decoded = yaw_true + torch.tensor([math.pi, 0.2, math.pi - 0.3])  # backwards, right, backwards
    boxes[:, 6], boxes[:, 7] = decoded.sin(), decoded.cos()
    out = resolve_direction(boxes, pred, cams)
    got = torch.atan2(out[:, 6], out[:, 7])
    expected = yaw_true + torch.tensor([0.0, 0.2, -0.3])
    assert torch.allclose(torch.remainder(got - expected + math.pi, 2 * math.pi) - math.pi, torch.zeros(3), atol=1e-5)
    assert torch.equal(out[:, :6], boxes[:, :6]) and torch.equal(out[:, 8:], boxes[:, 8:])


def test_the_head_gives_unit_vectors():
    torch.manual_seed(0)
    out = RoIHeading(32, 7)(torch.randn(5, 32, 7, 7))
    assert out.shape == (5, 2) and torch.allclose(out.norm(dim=-1), torch.ones(5), atol=1e-5)
