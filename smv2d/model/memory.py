"""The previous-frame memory carried across the frames of a scene (reset at a scene start)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass
class FrameMemory:
    """What frame t-1 leaves for frame t (all detached). Points and velocities are in the t-1 ego frame."""

    centers: torch.Tensor  # (M', 3) decoded object centres of the RoI queries
    velocities: torch.Tensor  # (M', 2) decoded velocities
    embeddings: torch.Tensor  # (M', C) MASM appearance embeddings O_{t-1}
    features: torch.Tensor  # (M', C, r, r) RoI features
    Keq: torch.Tensor  # (M', 4, 4) equivalent intrinsics
    cam_to_ego: torch.Tensor  # (M', 4, 4) camera -> ego of each RoI's view
    boxes: torch.Tensor  # (M', 4) 2D boxes (input pixels)
    views: torch.Tensor  # (M',) camera index
    image_size: tuple[int, int]
    ego_to_global: torch.Tensor  # (4, 4)
    timestamp: float
    scene: str
    identities: torch.Tensor | None = None  # (M',) GT track identity of each RoI (-1 none; ours, for supervision)
    pixels: torch.Tensor | None = None  # (M', 3, r, r) normalised image crops of the RoIs (ours: model.stereo_pixels)
    images: torch.Tensor | None = None  # (N, 3, H, W) uint8 network-input images (ours: model.stereo_zncc_image)
    intrinsics: torch.Tensor | None = None  # (N, 3, 3) their camera intrinsics (ours: model.stereo_zncc_image)
    track_velocities: torch.Tensor | None = (
        None  # (M', 2) smoothed matched displacement / dt (ours: model.track_velocity)
    )
    track_known: torch.Tensor | None = None  # (M',) bool: the RoI had history, its track velocity is measured
    motion_velocities: torch.Tensor | None = (
        None  # (M', 2) what motion compensation follows (ours: model.motion_velocity)
    )

    @property
    def compensation_velocities(self) -> torch.Tensor:
        """(M', 2) the velocities that motion compensation follows: ``motion_velocities``, else the decoded ones."""
        return self.motion_velocities if self.motion_velocities is not None else self.velocities

    def motion_shift(self, dt: float) -> torch.Tensor:
        """(M', 3) each previous object's own motion over dt (ours: model.motion_compensation), t-1 ego frame."""
        return F.pad(self.compensation_velocities * dt, (0, 1))

    def __len__(self) -> int:
        return self.centers.shape[0]

    def ego_motion(self, ego_to_global_t: torch.Tensor) -> torch.Tensor:
        """Eq. 2: E_{t-1}^t = E_t^-1 E_{t-1}, mapping t-1 ego coordinates to t ego coordinates."""
        return torch.linalg.inv(ego_to_global_t.double()).float() @ self.ego_to_global.to(ego_to_global_t)

    def to(self, device) -> "FrameMemory":
        moved = {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in self.__dict__.items()}
        return FrameMemory(**moved)


TRACK_ALPHA = 0.5
"""alpha-beta filter gain of ``model.track_velocity``: the weight of the newest displacement, chosen offline on a
checkpoint's diagnostics (docs/experiments/motion.md#the-velocity-link)."""


def displacement_velocity(centres: torch.Tensor, matched_centres: torch.Tensor, dt: float) -> torch.Tensor:
    """(M, 2) BEV displacement / dt from the matched previous centres (in the current ego frame) to ``centres``."""
    return (centres[:, :2] - matched_centres[:, :2]) / max(dt, 1e-3)


def track_velocity(
    centres: torch.Tensor,
    matched_centres: torch.Tensor,
    previous: torch.Tensor,
    previous_known: torch.Tensor,
    history: torch.Tensor,
    dt: float,
    alpha: float = TRACK_ALPHA,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ours (``model.track_velocity``): the velocity a tracker estimates from matched positions. centres (M, 3)
    at t, matched_centres (M, 3) the matched previous centres moved into the t ego frame by the ego motion alone,
    previous (M, 2) / previous_known (M,) the matched RoI's own track velocity, history (M,) whether the match
    counts. -> (M, 2) velocities (0 without history) and (M,) known."""
    displacement = displacement_velocity(centres, matched_centres, dt)
    smoothed = torch.where(previous_known[:, None], alpha * displacement + (1 - alpha) * previous, displacement)
    return torch.where(history[:, None], smoothed, torch.zeros_like(smoothed)), history.clone()
