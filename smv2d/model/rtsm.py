"""RoI-level Temporal Stereo Matching (RTSM, Sec. III-B, purple block of Fig. 2): eq. 9, 12-15 -> p_stereo.

Each current RoI (reference) is matched to its most likely previous RoI n* = argmax_n A_t(m, n)
(the source, possibly in another camera). Around the prior depth d_m (eq. 9, 12) D depths are drawn
by SID in [d_m / alpha, alpha d_m] (eq. 13); every RoI pixel at every depth is warped into the source
RoI (eq. 14) and the source features are bilinearly sampled there; their inner product with the
reference features is the cost volume, regularised by a 3D CNN (paper) or the released MLP. The
depth read out (per-pixel argmax averaged over the RoI, paper; or the released expected depth) is
lifted to 3D at the RoI centre (eq. 15).

Ours (switches whose defaults keep the paper; docs/model.md, "RTSM"): a window spanning the prior and the
mono depth, a photometric ZNCC per hypothesis added to the logits (or alone: a plane sweep without a learnt
regulariser), a cosine feature cost, RoI-pooled logits, statistics of the sweep for the gate (and its parallax),
a log-prior around the temporal prior added to the logits (``prior_weight``).

The paper's argmax has no gradient; we keep its forward value and pass the gradient of the soft
expectation (straight-through), so the regulariser still learns from the detection losses.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from smv2d.model.geometry import pad_intrinsics, project, unproject
from smv2d.model.roi_features import roi_grid

PARALLAX_CAP = 100.0
"""RoI cells: the sweep's parallax is capped here (a hypothesis behind the source camera projects anywhere)."""

MOTION_EVIDENCE = 5
"""Columns of RTSM's ``motion_evidence`` (ours, the moving head's input with ``model.moving_head_sweep``)."""


def window_alpha(prior: torch.Tensor, alpha: float, min_width: float) -> torch.Tensor:
    """(M,) per-RoI alpha: the paper's alpha, widened (ours) where alpha d - d / alpha < ``min_width`` metres
    (alpha' solves d (alpha' - 1 / alpha') = min_width)."""
    a = torch.full_like(prior, alpha)
    if min_width <= 0:
        return a
    w = min_width / prior
    return torch.maximum(a, (w + torch.sqrt(w * w + 4)) / 2)


def sid_depths(prior: torch.Tensor, alpha: float | torch.Tensor, num: int) -> torch.Tensor:
    """Eq. 13: (M,) prior depths -> (M, D) spacing-increasing depths in [d / alpha, alpha d]."""
    return sid_between(prior / alpha, prior * alpha, num)


def sid_between(d_min: torch.Tensor, d_max: torch.Tensor, num: int) -> torch.Tensor:
    """(M,) bounds -> (M, D) depths spaced geometrically from d_min to d_max (eq. 13's spacing)."""
    k = torch.arange(num, device=d_min.device, dtype=d_min.dtype) / (num - 1)
    return d_min[:, None] * (d_max / d_min)[:, None] ** k[None, :]


def search_window(prior: torch.Tensor, alpha: float, min_width: float, mono: torch.Tensor | None = None):
    """(M,) lower and upper bounds of the search window: eq. 13's [d / alpha, alpha d] (widened to ``min_width``
    metres, ours), or with ``mono`` (ours) the span of both depths, each end with its own margin."""
    near = prior if mono is None else torch.minimum(prior, mono)
    far = prior if mono is None else torch.maximum(prior, mono)
    return near / window_alpha(near, alpha, min_width), far * window_alpha(far, alpha, min_width)


def warp_to_source(
    uv: torch.Tensor,
    depth: torch.Tensor,
    Keq: torch.Tensor,
    cam_to_ego: torch.Tensor,
    Keq_src: torch.Tensor,
    cam_to_ego_src: torch.Tensor,
    E: torch.Tensor,
    object_shift: torch.Tensor | None = None,
):
    """Eq. 14: reference-RoI pixels uv (M, P, 2) at depths (M, P) -> source-RoI pixels (M, P, 2) and depths.

    p_src = K_src M_ref2src K_ref^-1 [u d, v d, d, 1], with M_ref2src = T_src E^-1 T_ref^-1 (camera t ->
    ego t -> ego t-1 -> camera t-1); the source camera may differ from the reference camera.
    ``object_shift`` (M, 3), ours: the object's own motion over the interval in the t-1 ego frame, undone
    after E^-1 (the paper's warp is ego-only: static objects)."""
    to_previous = torch.linalg.inv(E).expand(Keq.shape[0], 4, 4)
    if object_shift is not None:
        undo = torch.eye(4, dtype=Keq.dtype, device=Keq.device).repeat(Keq.shape[0], 1, 1)
        undo[:, :3, 3] = -object_shift
        to_previous = undo @ to_previous
    M_ref2src = torch.linalg.inv(cam_to_ego_src) @ to_previous @ cam_to_ego
    P = Keq_src @ M_ref2src @ torch.linalg.inv(Keq)  # (M, 4, 4)
    h = torch.cat([uv * depth[..., None], depth[..., None], torch.ones_like(depth)[..., None]], dim=-1)
    out = h @ P.transpose(-1, -2)
    d_src = out[..., 2]
    return out[..., :2] / d_src.clamp(min=1e-5)[..., None], d_src


def read_depth(logits: torch.Tensor, depths: torch.Tensor, readout: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth logits (M, D, P) over the hypotheses (M, D) -> the RoI's depth (M,) and the softmax expectation (M,),
    both averaged over the P pixels. ``argmax``: the paper (forward the argmax, backward the expectation's gradient);
    ``expectation``: the released code."""
    soft = (logits.softmax(dim=1) * depths[:, :, None]).sum(dim=1).mean(dim=1)
    if readout == "argmax":
        hard = depths.gather(1, logits.argmax(dim=1)).mean(dim=1)
        return hard + soft - soft.detach(), soft  # forward: the paper's argmax; backward: the expectation
    return soft, soft


def real_match(A: torch.Tensor) -> torch.Tensor:
    """(M,) whether each row's top-1 column n* is a previous object rather than the dummy (A_t has M' + 1 columns)."""
    return A[:, :-1].max(dim=1).values > A[:, -1]


class CostRegularizer3D(nn.Module):
    """The paper's 3D CNN over the (D, H_roi, W_roi) cost volume -> per-pixel depth logits."""

    def __init__(self, hidden: int = 8, channels: int = 1):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv3d(channels, hidden, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv3d(hidden, hidden, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv3d(hidden, 1, 3, padding=1),
        )

    def forward(self, cost: torch.Tensor) -> torch.Tensor:  # (M, K, D, P) -> (M, D, P)
        M, K, D, P = cost.shape
        r = int(round(P**0.5))
        return self.net(cost.view(M, K, D, r, P // r)).view(M, D, P)


class CostRegularizerMLP(nn.Module):
    """The released code: the cost averaged over the RoI, then an MLP D -> 64 -> D."""

    def __init__(self, depths: int, hidden: int = 64, channels: int = 1):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(channels * depths, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, depths))

    def forward(self, cost: torch.Tensor) -> torch.Tensor:  # (M, K, D, P) -> (M, D, 1)
        return self.net(cost.mean(dim=3).flatten(1)).unsqueeze(2)


def normalise_crops(crops: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """(M, C, r, r) image crops -> zero mean, unit variance per RoI (a photometric cost invariant to gain / offset)."""
    mean = crops.mean(dim=(1, 2, 3), keepdim=True)
    std = crops.std(dim=(1, 2, 3), keepdim=True) if crops[0].numel() > 1 else torch.ones_like(mean)
    return (crops - mean) / (std + eps)


def standardise(x: torch.Tensor) -> torch.Tensor:
    """Zero mean, unit variance over dims 1-2 (channels and samples) of (M, C, P[, D]) samples."""
    return (x - x.mean(dim=(1, 2), keepdim=True)) / (x.std(dim=(1, 2), keepdim=True) + 1e-5)


def correlate(reference: torch.Tensor, sampled: torch.Tensor) -> torch.Tensor:
    """(M, D) ZNCC of normalised reference samples (M, C, P) with the source samples of every hypothesis
    (M, C, P, D), each hypothesis's samples normalised on their own."""
    return (reference[..., None] * standardise(sampled)).mean(dim=(1, 2))


def sample_views(images: torch.Tensor, views: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
    """Bilinear samples (M, C, Q) of images (N, C, H, W) at continuous pixel coordinates (M, Q, 2) in each RoI's
    view (M,) (pixel centres at i + 0.5, RoIAlign's aligned convention); outside the image reads zeros."""
    H, W = images.shape[-2:]
    out = images.new_zeros(views.shape[0], images.shape[1], pixels.shape[1])
    grid = pixels / pixels.new_tensor([W, H]) * 2 - 1
    for v in views.unique().tolist():
        sel = views == v
        out[sel] = (
            F.grid_sample(images[v : v + 1], grid[sel].reshape(1, -1, 1, 2), align_corners=False)
            .view(images.shape[1], int(sel.sum()), -1)
            .transpose(0, 1)
        )
    return out


@dataclass(frozen=True)
class StereoConfig:
    """RTSM's settings (the ``model.stereo_*`` fields; see their docs in ``ModelConfig``)."""

    depths: int = 8
    alpha: float = 1.2
    region: str = "roi"
    regularizer: str = "cnn3d"
    readout: str = "argmax"
    prior: str = "weighted"
    eps: float = 1e-6
    min_depth: float = 0.5
    prior_validity: bool = True
    min_window: float = 0.0  # ours
    lift: str = "center"  # ours: mono
    pixels: bool = False  # ours
    roi_pooling: bool = False  # ours
    window: str = "prior"  # ours: prior+mono
    zncc_logits: bool = False  # ours
    cosine_cost: bool = False  # ours
    zncc_only: bool = False  # ours
    zncc_image: int = 0  # ours
    correlate_first: bool = True  # ours (speed, the same values)
    prior_weight: float = 0.0  # ours
    sweep: bool = True  # ours: False = the eq. 12 prior depth as the stereo depth (no sweep)


@dataclass
class StereoInputs:
    """What RTSM reads for the M current RoIs and the M' previous ones of the frame memory."""

    A: torch.Tensor
    """(M, M'+1) the association matrix A_t."""
    aligned: torch.Tensor
    """(M', 3) the history points in the current ego frame (eq. 3)."""
    current: dict[str, torch.Tensor]
    """RoI dict: features (M, C, r, r), Keq and cam_to_ego (M, 4, 4)."""
    previous: Any
    """The ``FrameMemory`` (features, Keq, cam_to_ego, pixels, images, intrinsics, views of the previous RoIs)."""
    E: torch.Tensor
    """(4, 4) ego motion t-1 -> t."""
    object_shift: torch.Tensor | None = None
    """Ours: (M', 3) each previous object's motion over the interval (t-1 ego frame)."""
    mono_uv: torch.Tensor | None = None
    """Ours: (M, 2) where eq. 15 lifts with ``lift = mono``."""
    pixels: torch.Tensor | None = None
    """Ours: (M, 3, r, r) normalised image crops (``pixels``)."""
    mono_depth: torch.Tensor | None = None
    """Ours: (M,) the mono prior's camera depth (``window = prior+mono`` and the gate's disagreement statistic)."""
    photo: dict | None = None
    """Ours (``zncc_image``): the current images (N, 3, H, W) in [0, 1], their intrinsics and the RoIs' views."""


class RoITemporalStereo(nn.Module):
    def __init__(self, roi_size: int, config: StereoConfig = StereoConfig()):
        super().__init__()
        self.roi_size, self.config = roi_size, config
        for name, value in dataclasses.asdict(config).items():  # self.depths, self.alpha, ... read like the fields
            setattr(self, name, value)
        self.zncc_logits = config.zncc_logits and config.pixels
        self.zncc_image = config.zncc_image if self.zncc_logits else 0
        channels = 2 if config.pixels else 1
        if self.zncc_logits:  # ours: a learnt temperature on the photometric ZNCC, softplus(20) = 20 at the start
            self.zncc_temperature = nn.Parameter(torch.tensor(20.0))
        if config.zncc_only and self.zncc_logits:  # ours: no learnt regulariser, the ZNCC skip alone (a plane sweep)
            self.regularizer = None
        elif config.regularizer == "cnn3d":
            self.regularizer = CostRegularizer3D(channels=channels)
        else:
            self.regularizer = CostRegularizerMLP(config.depths, channels=channels)

    def prior_centres(self, A: torch.Tensor, aligned: torch.Tensor) -> torch.Tensor:
        """Eq. 9: each row of A_t weights the aligned history points (normalised by the real mass)."""
        real = A[:, :-1]
        if self.prior == "argmax":  # ours: the matched object's centre only (the one RTSM warps into)
            return aligned[real.argmax(dim=1)] if real.shape[1] else aligned.new_zeros(A.shape[0], 3)
        if self.prior == "topk":  # released: top-k matches covering 90 % of the row's mass, at most 8
            k = min(8, real.shape[1])
            vals, idx = real.topk(k, dim=1)
            keep = (vals.cumsum(1) - vals) < 0.9 * real.sum(1, keepdim=True)
            real = torch.zeros_like(real).scatter(1, idx, vals * keep)
        weights = real / real.sum(dim=1, keepdim=True).clamp(min=self.eps)
        return weights @ aligned

    def history_mask(self, A: torch.Tensor, raw_depth: torch.Tensor, prior_uv: torch.Tensor) -> torch.Tensor:
        """Which RoIs have a usable history. The paper (eq. 20): real mass > eps. With ``prior_validity`` also
        the row's argmax is a real column (not the dummy), the eq. 9 prior is in front of the camera and it
        projects within one RoI size of its RoI (RoI frame: [-r, 2r]); otherwise the mono prior is used."""
        has = A[:, :-1].sum(dim=1) > self.eps
        if not self.prior_validity:
            return has
        r = self.roi_size
        near = ((prior_uv > -r) & (prior_uv < 2 * r)).all(dim=1)
        return has & real_match(A) & (raw_depth > self.min_depth) & near

    @staticmethod
    def motion_evidence(
        zncc: torch.Tensor | None,
        depths: torch.Tensor,
        d_prior: torch.Tensor,
        d_mono: torch.Tensor | None,
        depth: torch.Tensor,
    ) -> torch.Tensor:
        """Ours (``model.moving_head_sweep``; from forward's ``zncc``, ``hypotheses``, ``prior_depth`` and ``depth``, only
        when the moving head reads it): (M, MOTION_EVIDENCE), detached, what the sweep says about a static
        world: the ZNCC (M, D; None: zeros) at the hypothesis nearest the eq. 12 prior, where a static object's
        ego-warped previous view lands, its best ZNCC in the window and log(that hypothesis / prior), then
        log(prior / mono) and log(stereo / mono) (zeros without the mono depth)."""
        M = len(depths)
        photometric = depths.new_zeros(M, 3)
        if zncc is not None:
            z = zncc.detach()
            at_prior = (depths.log() - d_prior.log()[:, None]).abs().argmin(dim=1, keepdim=True)
            best, peak = z.max(dim=1, keepdim=True)
            photometric = torch.cat(
                [z.gather(1, at_prior), best, (depths.gather(1, peak) / d_prior[:, None]).log()], dim=1
            )
        if d_mono is None:
            return torch.cat([photometric, depths.new_zeros(M, 2)], dim=1).detach()
        return torch.cat(
            [photometric, (d_prior / d_mono).log()[:, None], (depth / d_mono).log()[:, None]], dim=1
        ).detach()

    @staticmethod
    def zncc(pixels: torch.Tensor, source: torch.Tensor, grid: torch.Tensor, centre_of) -> torch.Tensor:
        """(M, D) zero-mean normalised cross-correlation of each RoI's (normalised) pixels with the source pixels
        sampled at every hypothesis (normalised per hypothesis over channels and RoI pixels)."""
        return correlate(centre_of(pixels), F.grid_sample(source, grid, align_corners=False))

    def image_zncc(
        self,
        Keq: torch.Tensor,
        c2e: torch.Tensor,
        depths: torch.Tensor,
        n_star: torch.Tensor,
        E: torch.Tensor,
        shift: torch.Tensor | None,
        photo: dict,
        previous_photo: dict,
    ) -> torch.Tensor:
        """Ours (``zncc_image``): (M, D) ZNCC of a g x g grid over each RoI, sampled in the full current image, with
        the previous image sampled where each grid point lands at each hypothesis (eq. 14 into the matched
        RoI's camera image). photo / previous_photo: images (N, 3, H, W) in [0, 1], intrinsics (N, 3, 3) and the
        RoIs' views (M,) / (M',)."""
        g, M, D = self.zncc_image, Keq.shape[0], depths.shape[1]
        uv = roi_grid(g, Keq.device, Keq.dtype) * (self.roi_size / g)  # RoI-frame coordinates, (Q, 2)
        Q = uv.shape[0]
        K_ref = pad_intrinsics(photo["intrinsics"])[photo["views"]]
        ref_pix, _ = warp_to_source(
            uv[None].expand(M, Q, 2),
            torch.ones(M, Q, device=Keq.device),
            Keq,
            c2e,
            K_ref,
            c2e,
            torch.eye(4, device=Keq.device),
        )  # same camera, same time
        src_views = previous_photo["views"][n_star]
        K_src = pad_intrinsics(previous_photo["intrinsics"])[src_views]
        uv_d = uv[None, :, None, :].expand(M, Q, D, 2).reshape(M, Q * D, 2)
        d = depths[:, None, :].expand(M, Q, D).reshape(M, Q * D)
        src_pix, src_depth = warp_to_source(uv_d, d, Keq, c2e, K_src, previous_photo["cam_to_ego"][n_star], E, shift)
        src_pix = torch.where((src_depth > 1e-3)[..., None], src_pix, src_pix.new_full((), -1e4))  # behind: outside
        ref = standardise(sample_views(photo["images"], photo["views"], ref_pix))  # (M, 3, Q)
        return correlate(ref, sample_views(previous_photo["images"], src_views, src_pix).view(M, 3, Q, D))

    def forward(self, x: StereoInputs, truth=None, prior_depth: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """-> p_stereo (M, 3) and what the sweep saw: its depth, the eq. 12 prior, the matched n*, the history mask,
        the window, the gate's sweep statistics (ours) and the parallax (ours, a diagnostic). ``truth`` is read by
        the oracle only (``OraclePriorStereo``), which passes ``prior_depth`` (M,): the eq. 12 prior where finite."""
        feats, Keq, c2e = x.current["features"], x.current["Keq"], x.current["cam_to_ego"]
        M, r = feats.shape[0], self.roi_size
        p_prior = self.prior_centres(x.A, x.aligned)
        P_ref = Keq @ torch.linalg.inv(c2e)  # K_eq^m T_i: ego -> RoI frame
        prior_uv, d_prior = project(P_ref, p_prior[:, None])  # eq. 12
        raw_depth, prior_uv = d_prior[:, 0], prior_uv[:, 0]
        history = self.history_mask(x.A, raw_depth, prior_uv)
        if prior_depth is not None:
            known = torch.isfinite(prior_depth)
            raw_depth = torch.where(known, prior_depth, raw_depth)
            history = history | (known & (x.A[:, :-1].sum(dim=1) > self.eps) & (raw_depth > self.min_depth))
        d_prior = raw_depth.clamp(min=self.min_depth)
        d_mono = x.mono_depth.clamp(min=self.min_depth) if x.mono_depth is not None else None
        near, far = search_window(d_prior, self.alpha, self.min_window, d_mono if self.window == "prior+mono" else None)
        depths = sid_between(near, far, self.depths)  # eq. 13, (M, D)
        uv, centre_of = self._region(feats)
        n_star = x.A[:, :-1].argmax(dim=1)
        shift = x.object_shift[n_star] if x.object_shift is not None else None
        grid, parallax = self._warp(uv, depths, x, n_star, shift)  # eq. 14
        logits, zncc = self._depth_logits(x, grid, centre_of, depths, d_prior, n_star, shift)
        prob = logits.softmax(dim=1)
        depth, soft = read_depth(logits, depths, self.readout)
        statistics = self._sweep_statistics(prob, depth, d_mono, self.depths, near, far)
        if not self.sweep:  # ours, "temporal prior only": the association's depth, nothing from the cost volume
            depth = soft = d_prior
            statistics = torch.zeros_like(statistics)
        if self.lift == "mono" and x.mono_uv is not None:
            centre = x.mono_uv[:, None]
        else:
            centre = uv.new_tensor([[r / 2.0, r / 2.0]]).expand(M, 1, 2)
        p_stereo = unproject(torch.linalg.inv(P_ref), centre, depth[:, None])[:, 0]  # eq. 15
        return {
            "p_stereo": p_stereo,
            "depth": depth,
            "soft_depth": soft,
            "prior_depth": d_prior,
            "p_prior": p_prior,
            "matched": n_star,
            "real_match": real_match(x.A),
            "depth_prob": prob,
            "history": history,
            "window": torch.stack([depths[:, 0], depths[:, -1]], dim=1),
            "sweep_statistics": statistics,
            "parallax": parallax,
            "hypotheses": depths,
            "zncc": zncc,
        }

    def _region(self, feats: torch.Tensor):
        """The reference pixels (P, 2) of ``region`` and the function that reads their features (M, C, P)."""
        M, r = feats.shape[0], self.roi_size
        if self.region == "center":
            uv = feats.new_tensor([[r / 2.0, r / 2.0]])
            return uv, lambda x: F.grid_sample(x, x.new_zeros(M, 1, 1, 2), align_corners=False).flatten(2)
        return roi_grid(r, feats.device, feats.dtype), lambda x: x.flatten(2)

    def _warp(
        self, uv: torch.Tensor, depths: torch.Tensor, x: StereoInputs, n_star: torch.Tensor, shift: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. 14 for every reference pixel at every hypothesis -> the sampling grid (M, P, D, 2) in the matched
        source RoI and the parallax (M,): how many source-RoI cells the window's ends lie apart (a diagnostic)."""
        M, P, D, r = depths.shape[0], uv.shape[0], self.depths, self.roi_size
        uv_d = uv[None, :, None, :].expand(M, P, D, 2).reshape(M, P * D, 2)
        d = depths[:, None, :].expand(M, P, D).reshape(M, P * D)
        previous = x.previous
        uv_src, depth_src = warp_to_source(
            uv_d,
            d,
            x.current["Keq"],
            x.current["cam_to_ego"],
            previous.Keq[n_star],
            previous.cam_to_ego[n_star],
            x.E,
            shift,
        )
        ends = uv_src.detach().view(M, P, D, 2)[:, :, [0, -1]]
        parallax = (ends[:, :, 1] - ends[:, :, 0]).norm(dim=-1).mean(dim=1).clamp(max=PARALLAX_CAP)
        grid = (uv_src / r) * 2 - 1  # RoI pixel -> [-1, 1] (align_corners=False)
        grid = torch.where((depth_src > 1e-3)[..., None], grid, grid.new_full((), 2.0))  # behind: outside
        return grid.view(M, P, D, 2), parallax

    def _inner_product(
        self, ref: torch.Tensor, source: torch.Tensor, grid: torch.Tensor, centre_of, scale: float | None = None
    ) -> torch.Tensor:
        """(M, D, P) scaled inner products of the reference features with the source sampled at the grid."""
        M, P, D, _ = grid.shape
        r = self.roi_size
        scale = ref.shape[1] ** -0.5 if scale is None else scale
        if self.correlate_first:  # same values: bilinear sampling is linear, so <f, sample(g, q)> = sample(<f, g>, q)
            gram = centre_of(ref).transpose(1, 2) @ source.flatten(2)  # (M, P, r*r): every reference x source pixel
            cost = F.grid_sample(
                gram.reshape(M * P, 1, r, r), grid.reshape(M * P, 1, D, 2), align_corners=False
            )  # (M*P, 1, 1, D)
            return (cost.view(M, P, D) * scale).transpose(1, 2)  # (M, D, P)
        sampled = F.grid_sample(source, grid, align_corners=False)  # (M, C', P, D)
        return ((centre_of(ref)[:, :, :, None] * sampled).sum(dim=1) * scale).transpose(1, 2)  # (M, D, P)

    def _depth_logits(
        self,
        x: StereoInputs,
        grid: torch.Tensor,
        centre_of,
        depths: torch.Tensor,
        d_prior: torch.Tensor,
        n_star: torch.Tensor,
        shift: torch.Tensor | None,
    ):
        """The cost volume, regularised -> depth logits (M, D, P or 1), and the ZNCC per hypothesis (ours, or None)."""
        feats, previous = x.current["features"], x.previous
        M = feats.shape[0]
        if self.regularizer is None:
            logits = feats.new_zeros(M, self.depths, 1)
        else:
            if (
                self.cosine_cost
            ):  # ours: unit-length feature vectors, so that the cost measures similarity, not magnitude
                costs = [
                    self._inner_product(
                        F.normalize(feats, dim=1), F.normalize(previous.features[n_star], dim=1), grid, centre_of, 1.0
                    )
                ]
            else:
                costs = [self._inner_product(feats, previous.features[n_star], grid, centre_of)]
            if self.pixels:  # ours: the photometric cost of the image crops
                costs.append(self._inner_product(x.pixels, previous.pixels[n_star], grid, centre_of))
            logits = self.regularizer(torch.stack(costs, dim=1))  # (M, K, D, P) -> (M, D, P or 1)
        zncc = None
        if self.zncc_logits:  # ours: the RoI's photometric ZNCC per hypothesis, a skip around the regulariser
            if self.zncc_image:
                zncc = self.image_zncc(
                    x.current["Keq"],
                    x.current["cam_to_ego"],
                    depths,
                    n_star,
                    x.E,
                    shift,
                    x.photo,
                    previous_photo(previous),
                )
            else:
                zncc = self.zncc(x.pixels, previous.pixels[n_star], grid, centre_of)
            logits = logits + F.softplus(self.zncc_temperature) * zncc[:, :, None]
        if self.prior_weight > 0:  # ours: a Gaussian log-prior in log depth around the eq. 12 prior (a Bayesian sweep)
            logits = logits - self.prior_weight * (depths.log() - d_prior.log()[:, None])[:, :, None] ** 2
        if self.roi_pooling:  # ours: one distribution per RoI, so that background pixels cannot average it out
            logits = logits.mean(dim=2, keepdim=True)
        return logits, zncc

    @staticmethod
    def _sweep_statistics(
        prob: torch.Tensor,
        depth: torch.Tensor,
        d_mono: torch.Tensor | None,
        num: int,
        near: torch.Tensor,
        far: torch.Tensor,
    ) -> torch.Tensor:
        """Ours (the gate's inputs): (M, SWEEP_STATISTICS) peak probability, normalised entropy, window log-width and
        |log(stereo / mono)| of the sweep's RoI-pooled depth distribution."""
        pooled = prob.detach().mean(dim=2)  # (M, D)
        entropy = -(pooled * pooled.clamp(min=1e-9).log()).sum(dim=1) / math.log(num)
        disagreement = (depth.detach() / d_mono).log().abs() if d_mono is not None else torch.zeros_like(depth)
        return torch.stack([pooled.max(dim=1).values, entropy, (far / near).log(), disagreement], dim=1)


def previous_photo(memory) -> dict:
    """Ours (``zncc_image``): the memory's images in [0, 1], intrinsics, RoI views and cameras."""
    return {
        "images": memory.images.float() / 255.0,
        "intrinsics": memory.intrinsics,
        "views": memory.views,
        "cam_to_ego": memory.cam_to_ego,
    }
