"""The previous-frame memory carried across the frames of a scene (reset at a scene start)."""

from __future__ import annotations

from dataclasses import dataclass

import torch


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

    def __len__(self) -> int:
        return self.centers.shape[0]

    def ego_motion(self, ego_to_global_t: torch.Tensor) -> torch.Tensor:
        """Eq. 2: E_{t-1}^t = E_t^-1 E_{t-1}, mapping t-1 ego coordinates to t ego coordinates."""
        return torch.linalg.inv(ego_to_global_t.double()).float() @ self.ego_to_global.to(ego_to_global_t)

    def to(self, device) -> "FrameMemory":
        moved = {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in self.__dict__.items()}
        return FrameMemory(**moved)

