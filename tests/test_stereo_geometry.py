"""The world and the eq. 14 warp are consistent with stereo: with the true match and the true depth as the
prior (both oracles) and image pixels as the features, the raw cost volume (no regulariser) keeps the RTSM
depth near the true depth for static objects, where a wrong source RoI scatters it.

What this does not show: with the prior 10 % off, the same raw 7x7 photometric cost picks the hypothesis
nearest the truth for only about a quarter of the side-camera RoIs (measured at 192x96 and 384x192; README,
"Temporal stereo"): at RoI resolution the hypotheses move the source samples by about one RoI cell."""

import torch
from torchvision.ops import roi_align

from smv2d.data.loader import TorchDataset
from smv2d.data.nuscenes_dataset import NuScenesDataset
from smv2d.data.synth.nuscenes_writer import VERSION
from smv2d.model.geometry import apply_transform
from smv2d.model.roi_features import equivalent_intrinsics
from smv2d.model.rtsm import RoITemporalStereo


class RawCost(torch.nn.Module):
    def forward(self, cost):  # (M, K, D, P): the learned-feature channel, unregularised
        return cost[:, 0]


def _pixels(item, v):
    im = item["current"]["images"][v:v + 1].float() / 255
    return im - im.mean(dim=(2, 3), keepdim=True)


def _relative_errors(ds, shuffle_source: bool):
    rtsm = RoITemporalStereo(7, depths=8, alpha=1.2)
    rtsm.regularizer = RawCost()
    errors = []
    for i in range(1, len(ds)):
        prev, cur = ds[i - 1], ds[i]
        if cur["scene_start"]:
            continue
        E = torch.linalg.inv(cur["current"]["ego_to_global"].double()).float() @ prev["current"]["ego_to_global"]
        for v in range(len(cur["boxes2d"])):
            gb, gi, pb, pi = cur["boxes2d"][v], cur["boxes2d_index"][v], prev["boxes2d"][v], prev["boxes2d_index"][v]
            for k in range(len(gb)):
                same = (prev["gt"]["instance"][pi] == cur["gt"]["instance"][gi[k]]).nonzero()
                speed = float(torch.nan_to_num(cur["gt"]["velocities"][gi[k]]).norm())
                if len(same) == 0 or speed > 0.5 or (gb[k, 2:] - gb[k, :2]).min() < 4:
                    continue
                j = int(same[0]) if not shuffle_source else (int(same[0]) + 1) % len(pb)
                c2e = cur["current"]["cam_to_ego"][v:v + 1]
                depth = apply_transform(torch.linalg.inv(c2e), cur["gt"]["centers"][gi[k]][None, None])[0, 0, 2:3]
                if depth < 2:
                    continue
                rois = [roi_align(_pixels(x, v), torch.cat([torch.zeros(1, 1), b[None]], 1), 7, 1.0, 2, True)
                        for x, b in ((cur, gb[k]), (prev, pb[j]))]
                Keq = [equivalent_intrinsics(x["current"]["intrinsics"][v:v + 1], b[None], 7) for x, b in ((cur, gb[k]), (prev, pb[j]))]
                out = rtsm(torch.tensor([[1.0, 0.0]]), apply_transform(E, prev["gt"]["centers"][pi[j]][None]),
                           {"features": rois[0], "Keq": Keq[0], "cam_to_ego": c2e}, rois[1], Keq[1], c2e, E,
                           oracle_depth=depth)
                errors.append(float((out["depth"][0] - depth).abs() / depth))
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
