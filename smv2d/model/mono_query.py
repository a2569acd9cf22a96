"""The monocular query generator: MV2D's dynamic object query generator (DOQG) -> p_mono.

Per RoI: conv3x3 -> average pool -> FC, concatenated with the flattened 4x4 equivalent intrinsics
(scaled by 0.1, zeroed for boxes under 4 px), an MLP, and a linear layer to (u, v, d): the RoI-frame
pixel position and the depth of the object centre, lifted with the inverse of (K_eq x T)
(docs/reference.md#mv2d-mono-query-generator-doqg).
"""

from __future__ import annotations

import torch
from torch import nn

from smv2d.model.geometry import unproject


class MonoQueryGenerator(nn.Module):
    def __init__(
        self, in_channels: int, roi_size: int, hidden_dims: int = 1024, embed_dims: int = 256, init_depth: float = 15.0
    ):
        super().__init__()
        self.roi_size = roi_size
        self.conv = nn.Sequential(nn.Conv2d(in_channels, in_channels, 3, padding=1), nn.ReLU(inplace=True))
        self.fc = nn.Sequential(nn.Linear(in_channels, hidden_dims), nn.ReLU(inplace=True))
        self.mlp = nn.Sequential(
            nn.Linear(hidden_dims + 16, embed_dims * 2),
            nn.ReLU(inplace=True),
            nn.Linear(embed_dims * 2, embed_dims),
            nn.ReLU(inplace=True),
        )
        self.to_uvd = nn.Linear(embed_dims, 3)
        nn.init.zeros_(self.to_uvd.weight)
        nn.init.zeros_(self.to_uvd.bias)
        self.log_init_depth = float(torch.log(torch.tensor(init_depth)))

    def forward(
        self, roi_features: torch.Tensor, Keq: torch.Tensor, cam_to_ego: torch.Tensor, boxes: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """roi_features (M, C, r, r); Keq, cam_to_ego (M, 4, 4); boxes (M, 4) -> p_mono (M, 3) in the ego frame."""
        x = self.fc(self.conv(roi_features).mean(dim=(2, 3)))
        small = ((boxes[:, 2] - boxes[:, 0]) < 4) | ((boxes[:, 3] - boxes[:, 1]) < 4)
        intrinsics = (Keq.flatten(1) * 0.1).masked_fill(small[:, None], 0.0)
        h = self.mlp(torch.cat([x, intrinsics], dim=1))
        raw = self.to_uvd(h)
        uv = self.roi_size / 2 + raw[:, :2]  # starts at the RoI centre
        depth = torch.exp(raw[:, 2] + self.log_init_depth)
        P_inv = cam_to_ego @ torch.linalg.inv(Keq)  # (K_eq T)^-1 with T = ego -> camera
        p_mono = unproject(P_inv, uv[:, None], depth[:, None])[:, 0]
        return {"p_mono": p_mono, "depth": depth, "uv": uv, "embedding": h}
