"""Batched torch geometry for the 3D stage: homogeneous transforms and sine encodings."""

from __future__ import annotations

import math

import torch


def to_homogeneous(x: torch.Tensor) -> torch.Tensor:
    return torch.cat([x, torch.ones_like(x[..., :1])], dim=-1)


def apply_transform(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """T (..., 4, 4) applied to points (..., P, 3) -> (..., P, 3)."""
    return (points @ T[..., :3, :3].transpose(-1, -2)) + T[..., None, :3, 3]


def camera_depth(points: torch.Tensor, cam_to_ego: torch.Tensor) -> torch.Tensor:
    """(M, 3) ego points, (M, 4, 4) camera->ego per point -> (M,) depth along each camera's axis: R^T (p - t)."""
    return torch.einsum("mj,mj->m", cam_to_ego[:, :3, 2], points - cam_to_ego[:, :3, 3])


def pad_intrinsics(K: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> the 4x4 form of eq. 10."""
    out = torch.zeros(*K.shape[:-2], 4, 4, dtype=K.dtype, device=K.device)
    out[..., :3, :3] = K
    out[..., 3, 3] = 1.0
    return out


def project(P: torch.Tensor, points: torch.Tensor, eps: float = 1e-5):
    """P (..., 4, 4) maps ego points (..., N, 3) to (u d, v d, d, 1): returns pixels (..., N, 2) and depth."""
    h = to_homogeneous(points) @ P.transpose(-1, -2)
    depth = h[..., 2]
    uv = h[..., :2] / depth.clamp(min=eps).unsqueeze(-1)
    return uv, depth


def unproject(P_inv: torch.Tensor, uv: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Inverse of ``project``: pixels (..., N, 2) at depths (..., N) -> ego points (..., N, 3)."""
    h = torch.cat([uv * depth.unsqueeze(-1), depth.unsqueeze(-1), torch.ones_like(depth).unsqueeze(-1)], dim=-1)
    return (h @ P_inv.transpose(-1, -2))[..., :3]


def sine_encoding(x: torch.Tensor, num_freqs: int = 6) -> torch.Tensor:
    """[sin(2^k pi x), cos(2^k pi x)] for k < num_freqs, per input dim: (..., D) -> (..., 2 D num_freqs)."""
    freqs = (2.0 ** torch.arange(num_freqs, dtype=x.dtype, device=x.device)) * math.pi
    angles = x.unsqueeze(-1) * freqs
    return torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)


def pos2embed(points: torch.Tensor, num_feats: int = 64, temperature: float = 10000.0) -> torch.Tensor:
    """PETR's pos2posemb3d: normalised points (..., 3) -> (..., 6 num_feats / 2 * ...) sine embedding."""
    scale = 2 * math.pi
    dim_t = torch.arange(num_feats, dtype=points.dtype, device=points.device)
    dim_t = temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / num_feats)
    pos = points.unsqueeze(-1) * scale / dim_t  # (..., 3, F)
    pos = torch.stack([pos[..., 0::2].sin(), pos[..., 1::2].cos()], dim=-1).flatten(-2)
    return pos.flatten(-2)  # (..., 3 F)
