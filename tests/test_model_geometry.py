"""Hand-derived checks of the 3D stage's geometry: eq. 11 (equivalent intrinsics), eq. 13, eq. 14."""

import numpy as np
import pytest
import torch
from torchvision.ops import roi_align

from smv2d.data.synth.rigs import NUSCENES_RIG
from smv2d.geometry import rot_z, se3
from smv2d.model.roi_features import equivalent_intrinsics, roi_grid
from smv2d.model.rtsm import RoITemporalStereo, StereoConfig, search_window, sid_depths, warp_to_source

torch.set_default_dtype(torch.float32)
W, H = 704, 256


def camera(name):
    spec = next(c for c in NUSCENES_RIG if c.name == name)
    return torch.tensor(spec.intrinsics(W, H), dtype=torch.float64), torch.tensor(
        spec.cam_to_ego(), dtype=torch.float64
    )


def full_projection(K, X_cam):
    uv = X_cam @ K.T
    return uv[:2] / uv[2]


def test_equivalent_intrinsics_equal_projecting_then_cropping_and_rescaling():
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[800.0, 0.0, 352.5], [0.0, 790.0, 128.25], [0.0, 0.0, 1.0]], dtype=torch.float64)
    boxes = torch.tensor(
        [[100.0, 50.0, 180.0, 130.0], [300.5, 10.25, 420.0, 250.0], [5.0, 5.0, 13.0, 21.0]], dtype=torch.float64
    )
    Keq = equivalent_intrinsics(K.expand(3, 3, 3), boxes, 7)
    for m in range(3):
        for _ in range(5):
            X = torch.cat(
                [
                    torch.rand(2, generator=g, dtype=torch.float64) * 6 - 3,
                    5 + 20 * torch.rand(1, generator=g, dtype=torch.float64),
                ]
            )
            u, v = full_projection(K, X)
            x1, y1, x2, y2 = boxes[m]
            expected = torch.stack([(u - x1) * 7 / (x2 - x1), (v - y1) * 7 / (y2 - y1)])
            p = Keq[m] @ torch.cat([X, torch.ones(1, dtype=torch.float64)])
            assert p[2] == pytest.approx(float(X[2]))  # the depth is unchanged
            torch.testing.assert_close(p[:2] / p[2], expected, atol=1e-4, rtol=0)


def test_roi_align_samples_at_the_roi_grid_of_the_equivalent_intrinsics():
    """Bin (i, j) of RoIAlign(aligned=True) samples image position x1 + (j + 0.5) w / 7: RoI pixel j + 0.5."""
    x = torch.arange(64, dtype=torch.float32) + 0.5  # the image coordinate of each pixel centre
    image = torch.stack([x[None, :].expand(48, 64), (torch.arange(48.0) + 0.5)[:, None].expand(48, 64)])[None]
    box = torch.tensor([[0.0, 10.0, 8.0, 40.0, 30.0]])
    out = roi_align(image, box, output_size=7, spatial_scale=1.0, sampling_ratio=1, aligned=True)[0]
    grid = roi_grid(7)
    torch.testing.assert_close(out[0].flatten(), 10.0 + grid[:, 0] * 30 / 7, atol=1e-4, rtol=0)
    torch.testing.assert_close(out[1].flatten(), 8.0 + grid[:, 1] * 22 / 7, atol=1e-4, rtol=0)


def test_sid_depths():
    d = sid_depths(torch.tensor([10.0, 40.0]), 1.2, 8)
    torch.testing.assert_close(d[:, 0], torch.tensor([10 / 1.2, 40 / 1.2]))
    torch.testing.assert_close(d[:, -1], torch.tensor([12.0, 48.0]))
    ratios = d[:, 1:] / d[:, :-1]
    torch.testing.assert_close(ratios, ratios[:, :1].expand_as(ratios))  # geometric: spacing grows with depth


def test_the_prior_plus_mono_window_spans_both_depths_with_the_papers_margins():
    prior, mono = torch.tensor([10.0, 30.0, 20.0]), torch.tensor([14.0, 24.0, 20.0])
    near, far = search_window(prior, 1.2, 0.0)  # eq. 13 alone
    torch.testing.assert_close(torch.stack([near, far]), torch.stack([prior / 1.2, prior * 1.2]))
    near, far = search_window(prior, 1.2, 0.0, mono)  # ours: [min / alpha, max alpha]
    torch.testing.assert_close(near, torch.tensor([10 / 1.2, 24 / 1.2, 20 / 1.2]))
    torch.testing.assert_close(far, torch.tensor([14 * 1.2, 36.0, 24.0]))
    near, far = search_window(torch.tensor([3.0]), 1.2, 4.0, torch.tensor([3.0]))  # the 4 m minimum still holds
    assert float(far - near) == pytest.approx(4.0, rel=1e-5)


@pytest.mark.parametrize(
    "ref_cam, src_cam, X_ego_t",
    [
        ("CAM_FRONT", "CAM_FRONT", [14.0, 1.0, 0.8]),
        ("CAM_FRONT_LEFT", "CAM_FRONT", [5.0, 6.0, 0.5]),  # the object changes camera between the frames
        ("CAM_BACK", "CAM_BACK_LEFT", [-10.0, 5.0, 1.3]),
    ],
)
def test_eq14_warp_sends_a_point_to_its_true_pixel_in_the_previous_roi(ref_cam, src_cam, X_ego_t):
    ego_prev = torch.tensor(se3(rot_z(0.3), [100.0, 50.0, 1.0]), dtype=torch.float64)
    ego_now = torch.tensor(
        se3(rot_z(0.38), [100.0 + 8 * np.cos(0.34), 50.0 + 8 * np.sin(0.34), 1.1]), dtype=torch.float64
    )
    E = torch.linalg.inv(ego_now) @ ego_prev  # eq. 2: t-1 ego -> t ego
    X_t = torch.tensor(X_ego_t, dtype=torch.float64)
    X_prev = (torch.linalg.inv(E) @ torch.cat([X_t, torch.ones(1, dtype=torch.float64)]))[:3]

    def roi(cam, X_ego):
        K, c2e = camera(cam)
        X_cam = (torch.linalg.inv(c2e) @ torch.cat([X_ego, torch.ones(1, dtype=torch.float64)]))[:3]
        assert X_cam[2] > 1.0
        u, v = full_projection(K, X_cam)
        assert 0 <= u < W and 0 <= v < H, (cam, u, v)
        box = torch.stack([u - 23.0, v - 11.0, u + 17.0, v + 29.0])[None]
        Keq = equivalent_intrinsics(K[None], box, 7)
        p = Keq[0] @ torch.cat([X_cam, torch.ones(1, dtype=torch.float64)])
        return Keq, c2e[None], p[:2] / p[2], p[2]

    Keq_ref, c2e_ref, uv_ref, depth = roi(ref_cam, X_t)
    Keq_src, c2e_src, uv_src_true, depth_src_true = roi(src_cam, X_prev)
    uv_src, depth_src = warp_to_source(uv_ref.view(1, 1, 2), depth.view(1, 1), Keq_ref, c2e_ref, Keq_src, c2e_src, E)
    torch.testing.assert_close(uv_src[0, 0], uv_src_true, atol=1e-3, rtol=0)
    assert float(depth_src[0, 0]) == pytest.approx(float(depth_src_true), abs=1e-6)


def test_the_argmax_prior_is_the_matched_centre_where_eq9_mixes_the_row():
    """stereo_prior = argmax (ours): a soft row (60 % object 0, 30 % object 1, 10 % dummy) gives eq. 9's
    mass-normalised mixture, the released top-k keeps both, argmax gives object 0's centre exactly."""
    A = torch.tensor([[0.6, 0.3, 0.1]])
    aligned = torch.tensor([[10.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
    prior = {
        p: RoITemporalStereo(7, StereoConfig(prior=p)).prior_centres(A, aligned) for p in ("weighted", "topk", "argmax")
    }
    assert torch.allclose(prior["weighted"], torch.tensor([[20 / 3, 10 / 3, 0.0]]))
    assert torch.allclose(prior["topk"], prior["weighted"])
    assert torch.equal(prior["argmax"], aligned[:1])
