"""The world and the eq. 14 warp are consistent with stereo: with the true match and the true depth as the
prior (both oracles) and image pixels as the features, the raw cost volume (no regulariser) keeps the RTSM
depth near the true depth for static objects, where a wrong source RoI scatters it.

With the prior 10 % off, the RoI's photometric ZNCC (``stereo_zncc_logits``, ours; each hypothesis's source
samples normalised on their own) moves the depth from the prior towards the truth for static objects in the
side cameras (lateral baseline)."""

from types import SimpleNamespace

import pytest
import torch
from torchvision.ops import roi_align

from smv2d.data.loader import TorchDataset
from smv2d.data.nuscenes_dataset import NuScenesDataset
from smv2d.data.synth.nuscenes_writer import VERSION
from smv2d.model.geometry import apply_transform
from smv2d.model.roi_features import equivalent_intrinsics
from smv2d.model.rtsm import RoITemporalStereo, StereoConfig, StereoInputs, normalise_crops


class RawCost(torch.nn.Module):
    def forward(self, cost):  # (M, K, D, P): the learned-feature channel, unregularised
        return cost[:, 0]


class NoCost(torch.nn.Module):
    def forward(self, cost):  # only the ZNCC skip speaks
        return cost.new_zeros(cost.shape[0], cost.shape[2], cost.shape[3])


def _previous(features, Keq, cam_to_ego, pixels=None, images=None, intrinsics=None, views=None):
    """The fields of a FrameMemory that RTSM reads of the previous RoIs."""
    return SimpleNamespace(
        features=features,
        Keq=Keq,
        cam_to_ego=cam_to_ego,
        pixels=pixels,
        images=images,
        intrinsics=intrinsics,
        views=views,
    )


SIDE = (1, 2, 4, 5)  # CAM_FRONT_RIGHT, CAM_BACK_RIGHT, CAM_BACK_LEFT, CAM_FRONT_LEFT


def _pixels(item, v):
    im = item["current"]["images"][v : v + 1].float() / 255
    return im - im.mean(dim=(2, 3), keepdim=True)


def _relative_errors(
    ds,
    shuffle_source: bool,
    prior_error: float = 0.0,
    zncc: bool = False,
    zncc_image: int = 0,
    wrong_image: bool = False,
):
    """Relative depth errors of RTSM for static objects with the true (or a shuffled) source RoI; the prior is
    the true depth times 1 -/+ ``prior_error`` (alternating); ``zncc``: side cameras, the ZNCC skip alone;
    ``zncc_image``: its full-image variant (``wrong_image``: the previous image of another frame)."""
    rtsm = RoITemporalStereo(
        7, StereoConfig(depths=8, alpha=1.2, pixels=zncc, zncc_logits=zncc, roi_pooling=zncc, zncc_image=zncc_image)
    )
    rtsm.regularizer = NoCost() if zncc else RawCost()
    errors = []
    for i in range(1, len(ds)):
        prev, cur = ds[i - 1], ds[i]
        if cur["scene_start"]:
            continue
        E = torch.linalg.inv(cur["current"]["ego_to_global"].double()).float() @ prev["current"]["ego_to_global"]
        for v in SIDE if zncc else range(len(cur["boxes2d"])):
            gb, gi, pb, pi = cur["boxes2d"][v], cur["boxes2d_index"][v], prev["boxes2d"][v], prev["boxes2d_index"][v]
            for k in range(len(gb)):
                same = (prev["gt"]["instance"][pi] == cur["gt"]["instance"][gi[k]]).nonzero()
                speed = float(torch.nan_to_num(cur["gt"]["velocities"][gi[k]]).norm())
                if len(same) == 0 or speed > 0.5 or (gb[k, 2:] - gb[k, :2]).min() < 4:
                    continue
                j = int(same[0]) if not shuffle_source else (int(same[0]) + 1) % len(pb)
                c2e = cur["current"]["cam_to_ego"][v : v + 1]
                depth = apply_transform(torch.linalg.inv(c2e), cur["gt"]["centers"][gi[k]][None, None])[0, 0, 2:3]
                if depth < 2:
                    continue
                rois = [
                    roi_align(_pixels(x, v), torch.cat([torch.zeros(1, 1), b[None]], 1), 7, 1.0, 2, True)
                    for x, b in ((cur, gb[k]), (prev, pb[j]))
                ]
                Keq = [
                    equivalent_intrinsics(x["current"]["intrinsics"][v : v + 1], b[None], 7)
                    for x, b in ((cur, gb[k]), (prev, pb[j]))
                ]
                prior = depth * (1 + prior_error * (-1) ** len(errors))
                previous = _previous(rois[1], Keq[1], c2e, normalise_crops(rois[1]) if zncc else None)
                photo = None
                if zncc_image:
                    source = ds[(i + len(ds) // 2) % len(ds)] if wrong_image else prev
                    views = torch.zeros(1, dtype=torch.long)
                    photo = {
                        "images": cur["current"]["images"][v : v + 1].float() / 255,
                        "views": views,
                        "intrinsics": cur["current"]["intrinsics"][v : v + 1],
                    }
                    previous.images, previous.views = source["current"]["images"][v : v + 1], views
                    previous.intrinsics = source["current"]["intrinsics"][v : v + 1]
                inputs = StereoInputs(
                    torch.tensor([[1.0, 0.0]]),
                    apply_transform(E, prev["gt"]["centers"][pi[j]][None]),
                    {"features": rois[0], "Keq": Keq[0], "cam_to_ego": c2e},
                    previous,
                    E,
                    pixels=normalise_crops(rois[0]) if zncc else None,
                    photo=photo,
                )
                out = rtsm(inputs, prior_depth=prior)
                errors.append(float((out["depth"][0].detach() - depth).abs() / depth))
    return torch.tensor(errors)


def test_the_raw_cost_volume_finds_the_true_depth_of_static_objects(nuscenes_world):
    right, wrong = [], []
    for split in ("synth_train", "synth_val"):
        ds = TorchDataset(NuScenesDataset(nuscenes_world, VERSION, split), (192, 96))
        right.append(_relative_errors(ds, False))
        wrong.append(_relative_errors(ds, True))
    right, wrong = torch.cat(right), torch.cat(wrong)
    assert len(right) >= 20
    # a random hypothesis in [d/1.2, 1.2 d] is off by ~9 % (median); the true match finds the depth
    assert right.median() < 0.05, right.median()
    assert right.median() < 0.6 * wrong.median(), (right.median(), wrong.median())


def test_the_zncc_refines_a_prior_that_is_ten_percent_off_in_the_side_cameras(nuscenes_world):
    errors = {}
    for shuffle in (False, True):
        errors[shuffle] = torch.cat(
            [
                _relative_errors(
                    TorchDataset(NuScenesDataset(nuscenes_world, VERSION, split), (192, 96)),
                    shuffle,
                    prior_error=0.1,
                    zncc=True,
                )
                for split in ("synth_train", "synth_val")
            ]
        )
    right, wrong = errors[False], errors[True]
    assert len(right) >= 10
    print(
        f"ZNCC, prior 10 % off, side cameras: median relative error {right.median():.3f} (shuffled source "
        f"{wrong.median():.3f}, n = {len(right)})"
    )
    assert right.median() < 0.07, right.median()  # the prior alone is off by 10 %
    assert right.median() < wrong.median(), (right.median(), wrong.median())


def test_the_full_image_zncc_refines_the_prior_at_least_as_well_as_the_crops(nuscenes_world):
    """Ours (``stereo_zncc_image``): a 14 x 14 grid sampled in the full images instead of the 7x7 crops."""
    errors = {}
    for wrong in (False, True):
        errors[wrong] = torch.cat(
            [
                _relative_errors(
                    TorchDataset(NuScenesDataset(nuscenes_world, VERSION, split), (192, 96)),
                    False,
                    prior_error=0.1,
                    zncc=True,
                    zncc_image=14,
                    wrong_image=wrong,
                )
                for split in ("synth_train", "synth_val")
            ]
        )
    crops = torch.cat(
        [
            _relative_errors(
                TorchDataset(NuScenesDataset(nuscenes_world, VERSION, split), (192, 96)),
                False,
                prior_error=0.1,
                zncc=True,
            )
            for split in ("synth_train", "synth_val")
        ]
    )
    right, wrong = errors[False], errors[True]
    print(
        f"full-image ZNCC, prior 10 % off, side cameras: median relative error {right.median():.3f} (crops "
        f"{crops.median():.3f}; another frame's image {wrong.median():.3f}, n = {len(right)})"
    )
    assert len(right) == len(crops) >= 10
    assert right.median() < 0.07 and right.median() <= crops.median() + 0.005, (right.median(), crops.median())
    assert right.median() < wrong.median(), (right.median(), wrong.median())


def _random_rtsm_inputs(M=12, Mp=9, C=16, r=7):
    g = torch.Generator().manual_seed(0)

    def cams(n):
        K = torch.eye(4).repeat(n, 1, 1)
        K[:, 0, 0] = K[:, 1, 1] = 5.0
        K[:, 0, 2] = K[:, 1, 2] = r / 2
        T = torch.eye(4).repeat(n, 1, 1)
        T[:, :3, 3] = torch.randn(n, 3, generator=g) * 0.3
        return K, T

    (K, T), (Kp, Tp) = cams(M), cams(Mp)
    A = torch.randn(M, Mp + 1, generator=g).softmax(1)
    aligned = torch.randn(Mp, 3, generator=g) + torch.tensor([0.0, 0.0, 12.0])
    feats = torch.randn(M, C, r, r, generator=g, requires_grad=True)
    previous = torch.randn(Mp, C, r, r, generator=g, requires_grad=True)
    E = torch.eye(4)
    E[0, 3] = 0.4
    return StereoInputs(A, aligned, {"features": feats, "Keq": K, "cam_to_ego": T}, _previous(previous, Kp, Tp), E)


def test_correlating_first_computes_the_cost_volume_that_sampling_first_computes():
    """model.stereo_correlate_first (the reference x source-RoI correlation matrix, sampled at the warped positions)
    against sampling the C source channels and taking the inner product: same depths, same gradients, for the
    entire RoI and the RoI centre (Table VII), the paper's and the cosine cost."""
    for region, cosine in (("roi", False), ("center", False), ("roi", True)):
        results = []
        for first in (True, False):
            torch.manual_seed(0)
            rtsm = RoITemporalStereo(
                7,
                StereoConfig(depths=8, region=region, cosine_cost=cosine, readout="expectation", correlate_first=first),
            )
            rtsm.regularizer = RawCost()  # the cost itself reaches the softmax
            inputs = _random_rtsm_inputs()
            out = rtsm(inputs)
            out["depth"].sum().backward()
            results.append((out["depth_prob"], inputs.current["features"].grad, inputs.previous.features.grad))
        assert results[0][0].std() > 1e-3  # the cost is not flat: the comparison can fail
        for a, b in zip(*results):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
    assert RoITemporalStereo(7).correlate_first  # the default


def test_the_depth_readouts_on_a_two_mode_distribution():
    from smv2d.model.rtsm import read_depth

    depths = torch.tensor([[10.0, 11, 12, 13, 14, 15, 16, 17]])
    logits = torch.tensor([[[0.0], [4.0], [3.0], [0.0], [0.0], [0.0], [3.5], [0.0]]], requires_grad=True)
    argmax, soft = read_depth(logits, depths, "argmax")
    assert (
        argmax.item() == pytest.approx(11.0) and 12.0 < soft.item() < 14.0
    )  # the second mode at 16 m pulls the expectation
    argmax.backward()
    assert logits.grad.abs().sum() > 0  # straight-through: the expectation's gradient
    assert read_depth(logits, depths, "expectation")[0].item() == pytest.approx(soft.item())


def test_without_the_sweep_the_stereo_depth_is_the_temporal_prior():
    """model.stereo_sweep = false (ours, the ladder's "temporal prior only"): eq. 12's prior depth is the stereo depth,
    lifted at the same pixel, and the gate's sweep statistics are zero; with the sweep the depth is the sweep's."""
    torch.manual_seed(0)
    swept = RoITemporalStereo(7, StereoConfig(depths=8, readout="expectation"))(_random_rtsm_inputs())
    torch.manual_seed(0)
    prior_only = RoITemporalStereo(7, StereoConfig(depths=8, readout="expectation", sweep=False))(_random_rtsm_inputs())
    torch.testing.assert_close(prior_only["depth"], prior_only["prior_depth"])
    assert not torch.allclose(swept["depth"], swept["prior_depth"])  # the sweep moves it
    torch.testing.assert_close(prior_only["prior_depth"], swept["prior_depth"])
    assert (prior_only["sweep_statistics"] == 0).all() and swept["sweep_statistics"].abs().sum() > 0
    # eq. 15 lifts the prior depth: the stereo point's camera depth is the prior's
    assert torch.isfinite(prior_only["p_stereo"]).all()
