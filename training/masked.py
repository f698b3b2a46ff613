"""The masked-chunk objective of discrete-diffusion policies (`python -m training.train --objective mask`).

Per sample, as MaskGIT and the discrete-diffusion VLAs that follow it (Discrete Diffusion VLA, LLaDA-VLA): a mask
ratio r = cos(pi u / 2) with u ~ U(0, 1) (the cosine schedule: many heavily masked chunks, since decoding starts from
a fully masked one), ceil(r w) of a block's w tokens replaced by the mask token, and cross-entropy on the masked
slots only (the visible ones are inputs). A share of samples is trained block-causally (block diffusion: Fast-dVLA,
BlockVLA): the chunk cut into blocks of whole time steps, each seeing the blocks before it, with its own mask ratio,
so that `block_diffusion` decodes in distribution; the rest see the whole chunk (`mask_predict`, `parallel`).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F


# share of samples trained with block-causal attention; their block widths are drawn uniformly among the proper
# divisors of the chunk in time steps (chunk 4: blocks of 1 or 2 steps)
BLOCK_SHARE = 0.5


def block_widths(action_dim: int, chunk: int) -> list[int]:
    """The block widths in tokens a chunk can be cut into: whole time steps, dividing the chunk (the chunk itself
    last)."""
    return [action_dim * s for s in range(1, chunk + 1) if chunk % s == 0]


def mask_batch(tokens: torch.Tensor, mask_id: int, action_dim: int, chunk: int, g: torch.Generator
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B, n) tokens -> (inputs with the masked slots set to mask_id, masked (B, n) bool, block width (B,)), drawn
    from `g`: a block width per sample, a mask ratio per block, which slots by a random order within the block."""
    B, n = tokens.shape
    widths = block_widths(action_dim, chunk)
    smaller = torch.tensor(widths[:-1] or widths)
    pick = torch.randint(len(smaller), (B,), generator=g)
    blocky = torch.rand(B, generator=g) < BLOCK_SHARE
    width = torch.where(blocky, smaller[pick], torch.full((B,), n))
    slot = torch.arange(n)
    block_of = slot[None] // width[:, None]                                # (B, n) block index of each slot
    n_blocks = n // int(widths[0])
    ratio = torch.cos(math.pi / 2 * torch.rand(B, n_blocks, generator=g))  # per (sample, block)
    count = torch.ceil(ratio.gather(1, block_of) * width[:, None]).clamp_min(1)   # tokens to mask in each block
    # rank of each slot inside its block under a random order: the `count` lowest are masked
    score = torch.rand(B, n, generator=g) + block_of.double()             # blocks apart, random inside
    order = score.argsort(1)
    rank = torch.empty_like(order)
    rank.scatter_(1, order, slot.expand(B, -1).contiguous())
    rank_in_block = rank - block_of * width[:, None]
    masked = rank_in_block < count
    return torch.where(masked, torch.full_like(tokens, mask_id), tokens), masked, width


def masked_loss(model, prefix: dict, tokens: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Cross-entropy on the masked slots of one drawn masking of the batch."""
    c = model.cfg
    inputs, masked, width = mask_batch(tokens.cpu(), c.mask_id, c.action_dim, c.chunk, g)
    dev = tokens.device
    logits = model.forward_masked(prefix, inputs.to(dev), width.to(dev))
    return F.cross_entropy(logits.float()[masked.to(dev)], tokens[masked.to(dev)])


def all_masked_logits(model, prefix: dict, tokens: torch.Tensor) -> torch.Tensor:
    """Validation at the hardest point of the schedule (training.train.evaluate's `logits` for this objective):
    every slot masked, one block; its argmax is what the `parallel` decoder outputs (OFT's one call)."""
    return model.forward_masked(prefix, torch.full_like(tokens, model.cfg.mask_id))
