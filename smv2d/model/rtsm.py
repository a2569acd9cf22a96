"""RoI-level Temporal Stereo Matching (RTSM, Sec. III-B, purple block of Fig. 2): eq. 9, 12-15 -> p_stereo.

Each current RoI (reference) is matched to its most likely previous RoI n* = argmax_n A_t(m, n)
(the source, possibly in another camera). Around the prior depth d_m (eq. 9, 12) D depths are drawn
by SID in [d_m / alpha, alpha d_m] (eq. 13); every RoI pixel at every depth is warped into the source
RoI (eq. 14) and the source features are bilinearly sampled there; their inner product with the
reference features is the cost volume, regularised by a 3D CNN (paper) or the released MLP. The
depth read out (per-pixel argmax averaged over the RoI, paper; or the released expected depth) is
lifted to 3D at the RoI centre (eq. 15).

The paper's argmax has no gradient; we keep its forward value and pass the gradient of the soft
expectation (straight-through), so the regulariser still learns from the detection losses.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from smv2d.model.geometry import project, unproject
from smv2d.model.roi_features import roi_grid


def sid_depths(prior: torch.Tensor, alpha: float, num: int) -> torch.Tensor:
    """Eq. 13: (M,) prior depths -> (M, D) spacing-increasing depths in [d / alpha, alpha d]."""
    d_min, d_max = prior / alpha, prior * alpha
    k = torch.arange(num, device=prior.device, dtype=prior.dtype) / (num - 1)
    return d_min[:, None] * (d_max / d_min)[:, None] ** k[None, :]


def warp_to_source(uv: torch.Tensor, depth: torch.Tensor, Keq: torch.Tensor, cam_to_ego: torch.Tensor,
                   Keq_src: torch.Tensor, cam_to_ego_src: torch.Tensor, E: torch.Tensor):
    """Eq. 14: reference-RoI pixels uv (M, P, 2) at depths (M, P) -> source-RoI pixels (M, P, 2) and depths.

    p_src = K_src M_ref2src K_ref^-1 [u d, v d, d, 1], with M_ref2src = T_src E^-1 T_ref^-1 (camera t ->
    ego t -> ego t-1 -> camera t-1); the source camera may differ from the reference camera."""
    M_ref2src = torch.linalg.inv(cam_to_ego_src) @ torch.linalg.inv(E) @ cam_to_ego
    P = Keq_src @ M_ref2src @ torch.linalg.inv(Keq)  # (M, 4, 4)
    h = torch.cat([uv * depth[..., None], depth[..., None], torch.ones_like(depth)[..., None]], dim=-1)
    out = h @ P.transpose(-1, -2)
    d_src = out[..., 2]
    return out[..., :2] / d_src.clamp(min=1e-5)[..., None], d_src


class CostRegularizer3D(nn.Module):
    """The paper's 3D CNN over the (D, H_roi, W_roi) cost volume -> per-pixel depth logits."""

    def __init__(self, hidden: int = 8):
        super().__init__()
        self.net = nn.Sequential(nn.Conv3d(1, hidden, 3, padding=1), nn.ReLU(inplace=True),
                                 nn.Conv3d(hidden, hidden, 3, padding=1), nn.ReLU(inplace=True),
                                 nn.Conv3d(hidden, 1, 3, padding=1))

    def forward(self, cost: torch.Tensor) -> torch.Tensor:  # (M, D, P) -> (M, D, P)
        M, D, P = cost.shape
        r = int(round(P ** 0.5))
        return self.net(cost.view(M, 1, D, r, P // r)).view(M, D, P)


class CostRegularizerMLP(nn.Module):
    """The released code: the cost averaged over the RoI, then an MLP D -> 64 -> D."""

    def __init__(self, depths: int, hidden: int = 64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(depths, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, depths))

    def forward(self, cost: torch.Tensor) -> torch.Tensor:
        return self.net(cost.mean(dim=2)).unsqueeze(2)  # (M, D, 1)


class RoITemporalStereo(nn.Module):
    def __init__(self, roi_size: int, depths: int = 8, alpha: float = 1.2, region: str = "roi",
                 regularizer: str = "cnn3d", readout: str = "argmax", prior: str = "weighted",
                 eps: float = 1e-6, min_depth: float = 0.5):
        super().__init__()
        self.roi_size, self.depths, self.alpha = roi_size, depths, alpha
        self.region, self.readout, self.prior, self.eps, self.min_depth = region, readout, prior, eps, min_depth
        self.regularizer = CostRegularizer3D() if regularizer == "cnn3d" else CostRegularizerMLP(depths)

    def prior_centres(self, A: torch.Tensor, aligned: torch.Tensor) -> torch.Tensor:
        """Eq. 9: each row of A_t weights the aligned history points (normalised by the real mass)."""
        real = A[:, :-1]
        if self.prior == "topk":  # released: top-k matches covering 90 % of the row's mass, at most 8
            k = min(8, real.shape[1])
            vals, idx = real.topk(k, dim=1)
            keep = (vals.cumsum(1) - vals) < 0.9 * real.sum(1, keepdim=True)
            real = torch.zeros_like(real).scatter(1, idx, vals * keep)
        weights = real / real.sum(dim=1, keepdim=True).clamp(min=self.eps)
        return weights @ aligned

    def forward(self, A: torch.Tensor, aligned: torch.Tensor, current: dict[str, torch.Tensor],
                previous_features: torch.Tensor, previous_Keq: torch.Tensor, previous_cam_to_ego: torch.Tensor,
                E: torch.Tensor) -> dict[str, torch.Tensor]:
        """A (M, M'+1); aligned (M', 3) history points in the current ego frame; current: RoI dict with
        features (M, C, r, r), Keq, cam_to_ego (M, 4, 4); previous_*: the memory's RoIs; E: t-1 -> t."""
        feats, Keq, c2e = current["features"], current["Keq"], current["cam_to_ego"]
        M, C, r = feats.shape[0], feats.shape[1], self.roi_size
        p_prior = self.prior_centres(A, aligned)
        P_ref = Keq @ torch.linalg.inv(c2e)  # K_eq^m T_i: ego -> RoI frame
        _, d_prior = project(P_ref, p_prior[:, None])  # eq. 12
        d_prior = d_prior[:, 0].clamp(min=self.min_depth)
        depths = sid_depths(d_prior, self.alpha, self.depths)  # eq. 13, (M, D)

        if self.region == "center":
            uv = feats.new_tensor([[r / 2.0, r / 2.0]])
            ref = F.grid_sample(feats, feats.new_zeros(M, 1, 1, 2), align_corners=False).view(M, C, 1)
        else:
            uv = roi_grid(r, feats.device, feats.dtype)
            ref = feats.flatten(2)  # (M, C, P)
        P = uv.shape[0]
        uv_d = uv[None, :, None, :].expand(M, P, self.depths, 2).reshape(M, P * self.depths, 2)
        d = depths[:, None, :].expand(M, P, self.depths).reshape(M, P * self.depths)

        n_star = A[:, :-1].argmax(dim=1)
        uv_src, depth_src = warp_to_source(uv_d, d, Keq, c2e, previous_Keq[n_star], previous_cam_to_ego[n_star], E)
        grid = (uv_src / r) * 2 - 1  # RoI pixel -> [-1, 1] (align_corners=False)
        grid = torch.where((depth_src > 1e-3)[..., None], grid, grid.new_full((), 2.0))  # behind: outside
        src = F.grid_sample(previous_features[n_star], grid.view(M, P, self.depths, 2), align_corners=False)
        cost = (ref[:, :, :, None] * src).sum(dim=1) / C ** 0.5  # (M, P, D) inner product
        cost = cost.transpose(1, 2)  # (M, D, P)
        logits = self.regularizer(cost)  # (M, D, P or 1)
        prob = logits.softmax(dim=1)
        soft = (prob * depths[:, :, None]).sum(dim=1).mean(dim=1)
        if self.readout == "argmax":
            hard = depths.gather(1, logits.argmax(dim=1)).mean(dim=1)
            depth = hard + soft - soft.detach()  # forward: the paper's argmax; backward: the expectation
        else:
            depth = soft
        centre = uv.new_tensor([[r / 2.0, r / 2.0]]).expand(M, 1, 2)
        p_stereo = unproject(torch.linalg.inv(P_ref), centre, depth[:, None])[:, 0]  # eq. 15
        return {"p_stereo": p_stereo, "depth": depth, "prior_depth": d_prior, "p_prior": p_prior,
                "matched": n_star, "depth_prob": prob}
