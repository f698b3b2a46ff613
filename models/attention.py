"""Attention masks of chunk-attention (discrete-diffusion) token models.

A discrete-diffusion VLA (Discrete Diffusion VLA, LLaDA-VLA, OpenVLA-OFT's parallel decoding) keeps causal attention
over its prefix, so the prefix is encoded once into a cache as for AR, and attends bidirectionally among its action
slots, so that every slot is predicted from all of them (those still masked included). Block diffusion (Fast-dVLA,
BlockVLA) cuts the chunk into blocks: a block sees the prefix, the blocks before it and itself, so finished blocks
stay in the cache and the next block is decoded on top of them.

One rule gives every mask: a prefix position sees the positions up to itself; an action position sees the whole
prefix and every action position whose block is not after its own. Blocks are counted in tokens from the first
action position; a block as wide as the chunk is plain bidirectional attention.
"""
from __future__ import annotations

from functools import lru_cache

import torch


def chunk_mask(first: int, rows: int, prefix_len: int, block: int | torch.Tensor,
               device: torch.device | str = "cpu") -> torch.Tensor:
    """Which positions rows attend to: rows are positions first..first+rows-1, columns 0..first+rows-1 (the cached
    rows and the rows themselves); `prefix_len` is where the action slots begin. -> (rows, first+rows) bool for an
    int `block`, (B, 1, rows, first+rows) for a (B,) tensor of per-sample block widths (training draws one per
    sample)."""
    if isinstance(block, int):
        return _chunk_mask(first, rows, prefix_len, block, str(device))
    r = torch.arange(first, first + rows, device=device)[:, None]
    c = torch.arange(first + rows, device=device)[None]
    w = block.to(device).view(-1, 1, 1)
    action_row = r >= prefix_len
    same_or_before = (c - prefix_len).div(w, rounding_mode="floor") <= (r - prefix_len).div(w, rounding_mode="floor")
    seen = torch.where(action_row, (c < prefix_len) | same_or_before, c <= r)
    return seen[:, None]


@lru_cache(maxsize=256)
def _chunk_mask(first: int, rows: int, prefix_len: int, block: int, device: str) -> torch.Tensor:
    # the same few shapes recur at every call of a policy: built once each
    if block < 1:
        raise ValueError(f"block width {block}: valid: a positive number of tokens")
    return chunk_mask(first, rows, prefix_len, torch.tensor([block]), device)[0, 0]
