"""The sparse decoder (Sec. III-D, MV2D): self-attention across all queries; cross-attention restricted
to each query's own RoI and its correlated RoIs (S: the top-1 RoI hit by its epipolar samples in every
other view; T: also its top matched RoIs of the previous frame). Every layer adds the same initial
reference-point embedding (no iterative refinement). Order: self-attn, norm, cross-attn, norm, FFN, norm.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from smv2d.model.geometry import pad_intrinsics, pos2embed, project, unproject


@dataclass
class KeySet:
    """Each query's cross-attention keys as indices into one pool of RoI tokens, so that every token is
    projected to K / V once per layer, not once per query that reads it (MV2D's semantics unchanged)."""

    tokens: torch.Tensor
    """(R, T, C) the pool: T = r*r tokens of every RoI (current frame, then the previous frame's for T)."""
    pos: torch.Tensor
    """(R, T, C) their position embeddings."""
    index: torch.Tensor
    """(Q, n) long: the RoIs of each query's key set (its own, its correlated ones, its matched previous ones)."""
    mask: torch.Tensor
    """(Q, n) bool: True = not part of the set (no correlated RoI in that view; a negligible match)."""

    def gathered(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The per-query copies (Q, n*T, C) keys, key positions and the (Q, n*T) padding mask."""
        T = self.tokens.shape[1]
        return (
            self.tokens[self.index].flatten(1, 2),
            self.pos[self.index].flatten(1, 2),
            self.mask[:, :, None].expand(-1, -1, T).flatten(1),
        )


class SparseDecoderLayer(nn.Module):
    def __init__(self, dims: int, heads: int, ffn_dims: int, dropout: float, project_once: bool = True):
        super().__init__()
        self.project_once = project_once
        self.self_attn = nn.MultiheadAttention(dims, heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(dims, heads, dropout=dropout, batch_first=True)
        self.ffn = nn.Sequential(
            nn.Linear(dims, ffn_dims), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(ffn_dims, dims)
        )
        self.norms = nn.ModuleList([nn.LayerNorm(dims) for _ in range(3)])
        self.dropout = nn.Dropout(dropout)

    def forward(self, query, query_pos, keys, key_pos=None, key_mask=None):
        """query, query_pos (Q, C); keys a ``KeySet``, or tensors: keys, key_pos (Q, T, C) per query (or (1, T, C)
        shared); key_mask (Q|1, T) True = ignore."""
        q = query + query_pos
        x = self.self_attn(q[None], q[None], query[None], need_weights=False)[0][0]
        query = self.norms[0](query + self.dropout(x))
        q = query + query_pos
        if isinstance(keys, KeySet) and self.project_once:
            x = self._cross_attention_projected_once(q, keys)
        elif isinstance(keys, KeySet):  # the per-query path (kept to measure against: model.decoder_project_once)
            keys, key_pos, key_mask = keys.gathered()
            x = self.cross_attn(q[:, None], keys + key_pos, keys, key_padding_mask=key_mask, need_weights=False)[0][
                :, 0
            ]
        elif keys.shape[0] == 1 and query.shape[0] != 1:  # shared key set (fixed queries)
            x = self.cross_attn(q[None], keys + key_pos, keys, key_padding_mask=key_mask, need_weights=False)[0][0]
        else:
            x = self.cross_attn(q[:, None], keys + key_pos, keys, key_padding_mask=key_mask, need_weights=False)[0][
                :, 0
            ]
        query = self.norms[1](query + self.dropout(x))
        return self.norms[2](query + self.dropout(self.ffn(query)))

    def _cross_attention_projected_once(self, q: torch.Tensor, keys: KeySet) -> torch.Tensor:
        """``self.cross_attn`` (its weights, its dropout) with K / V projected once per pooled token, then
        gathered per query: the same outputs as the per-query path within float tolerance."""
        attn = self.cross_attn
        Q, C = q.shape
        H = attn.num_heads
        w_q, w_k, w_v = attn.in_proj_weight.chunk(3)
        b_q, b_k, b_v = attn.in_proj_bias.chunk(3)
        k_pool = F.linear(keys.tokens + keys.pos, w_k, b_k)  # (R, T, C): each token once
        v_pool = F.linear(keys.tokens, w_v, b_v)
        n, T = keys.index.shape[1], keys.tokens.shape[1]
        # index_select, not k_pool[index]: its backward is an index_add_, ~10x faster on the CPU than the
        # accumulating index_put_ of advanced indexing
        rows = keys.index.flatten()
        k = k_pool.index_select(0, rows).view(Q, n * T, H, C // H).transpose(1, 2)  # (Q, H, n*T, d)
        v = v_pool.index_select(0, rows).view(Q, n * T, H, C // H).transpose(1, 2)
        allowed = ~keys.mask[:, None, None, :, None].expand(Q, 1, 1, n, T).reshape(Q, 1, 1, n * T)
        out = F.scaled_dot_product_attention(
            F.linear(q, w_q, b_q).view(Q, H, 1, C // H),
            k,
            v,
            attn_mask=allowed,
            dropout_p=attn.dropout if self.training else 0.0,
        )
        return attn.out_proj(out.reshape(Q, C))


class SparseDecoder(nn.Module):
    def __init__(self, dims: int, layers: int, heads: int, ffn_dims: int, dropout: float, project_once: bool = True):
        super().__init__()
        self.layers = nn.ModuleList(
            [SparseDecoderLayer(dims, heads, ffn_dims, dropout, project_once) for _ in range(layers)]
        )
        self.query_pos = nn.Sequential(nn.Linear(3 * (dims // 2), dims), nn.ReLU(inplace=True), nn.Linear(dims, dims))
        self.dims = dims

    def position(self, reference: torch.Tensor) -> torch.Tensor:
        """Embedding of normalised reference points (Q, 3), PETR's pos2posemb3d + MLP."""
        return self.query_pos(pos2embed(reference, self.dims // 2))

    def forward(self, query, reference, keys, key_pos=None, key_mask=None) -> torch.Tensor:
        """-> (L, Q, C): the output of every layer (each supervised)."""
        pos = self.position(reference)
        outs = []
        for layer in self.layers:
            query = layer(query, pos, keys, key_pos, key_mask)
            outs.append(query)
        return torch.stack(outs)


def correlated_rois(
    boxes: torch.Tensor,
    views: torch.Tensor,
    Keq: torch.Tensor,
    cam_to_ego: torch.Tensor,
    K: torch.Tensor,
    all_cam_to_ego: torch.Tensor,
    image_size: tuple[int, int],
    roi_size: int,
    grid: int = 4,
    depths: tuple[float, float, int] = (0.5, 70.0, 8),
) -> torch.Tensor:
    """MV2D's correlated RoIs: for each RoI, 16 points of its box x 8 depths in [0.5, 70] m are projected
    into every other view; the RoI there containing most of them is its correlate. -> (M, N_views) index
    of the correlated RoI per view (-1 for none and for the RoI's own view)."""
    M, N = boxes.shape[0], K.shape[0]
    out = torch.full((M, N), -1, dtype=torch.long, device=boxes.device)
    if M == 0:
        return out
    c = (torch.arange(grid, device=boxes.device, dtype=boxes.dtype) + 0.5) * roi_size / grid
    v, u = torch.meshgrid(c, c, indexing="ij")
    uv = torch.stack([u.flatten(), v.flatten()], -1)
    d = torch.linspace(depths[0], depths[1], depths[2], device=boxes.device, dtype=boxes.dtype)
    uv_d = uv[:, None].expand(-1, len(d), 2).reshape(-1, 2)
    dd = d[None].expand(len(uv), -1).reshape(-1)
    P_inv = cam_to_ego @ torch.linalg.inv(Keq)
    points = unproject(P_inv, uv_d[None].expand(M, -1, -1), dd[None].expand(M, -1))  # (M, S, 3)
    P_views = pad_intrinsics(K) @ torch.linalg.inv(all_cam_to_ego)  # (N, 4, 4)
    W, H = image_size
    for j in range(N):
        others = (views == j).nonzero(as_tuple=True)[0]
        if len(others) == 0:
            continue
        pix, depth = project(P_views[j], points)  # (M, S, 2)
        ok = (depth > 0.1) & (pix[..., 0] >= 0) & (pix[..., 0] < W) & (pix[..., 1] >= 0) & (pix[..., 1] < H)
        b = boxes[others]  # (R, 4)
        inside = (
            (pix[:, :, None, 0] >= b[:, 0])
            & (pix[:, :, None, 0] <= b[:, 2])
            & (pix[:, :, None, 1] >= b[:, 1])
            & (pix[:, :, None, 1] <= b[:, 3])
            & ok[:, :, None]
        )
        counts = inside.sum(dim=1)  # (M, R)
        best, arg = counts.max(dim=1)
        hit = (best > 0) & (views != j)
        out[hit, j] = others[arg[hit]]
    return out
