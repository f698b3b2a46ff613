"""The transformer token model: a small decoder-only VLA that implements the TokenModel contract (DESIGN.md).

Sequence layout (every prefix in a batch has the same length, so batches need no padding masks):
    [instruction words (instr_len)] [perception: state tokens, object tokens, image patches] [proprio (0 or 1)]
    [action tokens ...]
The last prefix position predicts the first action token; action token i predicts token i+1.

Positions are learned absolute embeddings added at the input, so a token keeps its original position even after
FastV removes perception tokens from the cache of the deeper layers (each layer's cache records how many prefix
entries it dropped, `KVCache.offset`, and logical positions are translated to physical cache rows with it).

Two optional capabilities beyond the contract (a decoder or policy uses them when a model has them):
- `encode_instruction(instruction) -> InstructionKV`: the instruction precedes the observation, so under causal
  attention its keys and values do not depend on it; a policy computes them once per episode and passes them in the
  prefix (`prefix["instruction_kv"]`), and every prefill then runs only the observation tokens (exact).
- `prefill_block(prefix, tokens)`: the prefix and a block of action tokens in one forward call (one-forward decoding).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F

from models.attention import chunk_mask
from models.perception import ObjectPerception


@dataclass
class ModelConfig:
    action_dim: int = 7
    chunk: int = 4
    vocab_size: int = 256          # action bins
    d_model: int = 256
    n_layers: int = 4
    n_heads: int = 4
    ff_mult: int = 3
    dropout: float = 0.0
    instr_vocab: int = 1024
    instr_len: int = 16
    state_dim: int = 0             # low-dimensional perception, split into tokens of `state_chunk` values
    state_chunk: int = 3
    state_encoder: str = "chunk"   # chunk: one token per state_chunk values; mlp: an MLP of the whole state -> state_tokens
    state_tokens: int = 8
    # per-object perception: one token per row of obs["objects"] (object_slots rows of 1 + object_cols values: a kind
    # index, then the object's numbers), embedded as kind + slot + a projection of the numbers
    object_slots: int = 0
    object_cols: int = 0
    object_kinds: int = 64
    image_size: int = 0            # square RGB camera image; 0 = no camera
    patch: int = 8
    # linear: one projection of each patch x patch patch (a ViT's stem); conv: a small CNN of stride `patch` whose
    # feature map gives the same tokens, one per patch (robomimic's image encoders are convolutional)
    image_encoder: str = "linear"
    wrist_size: int = 0            # a second square camera (obs "wrist_image"), its tokens after the first's; 0 = none
    proprio_dim: int = 0
    # the action executed just before this chunk joins the proprio token: a scripted expert's phase (waiting for the
    # gripper, which way it was turning) is not in the current observation, but it is in what the robot just did
    prev_action: bool = False
    # a perception stage inside the model (models/perception.py, its config): the object rows come from the agent
    # view and wrist frames instead of obs["objects"], so a policy that reads objects runs on pixels alone
    perceive: dict | None = None
    suite: str = ""
    # causal: every position sees those before it (AR, Jacobi, speculative). chunk: a discrete-diffusion policy's
    # attention (models/attention.py): causal over the prefix, bidirectional inside the action chunk (or block-causal
    # over blocks of it), with a mask token (id vocab_size) for the slots still to decode; slot i predicts token i
    attention: str = "causal"
    # variable-length action tokens (FAST, models/fast.py): the most tokens a chunk takes, its end token included; the
    # end token is the last id (vocab_size - 1). 0: fixed-length chunks of action_dim x chunk bins
    max_tokens: int = 0

    @property
    def tokens_per_chunk(self) -> int:
        return self.max_tokens or self.action_dim * self.chunk

    @property
    def end_token(self) -> int | None:
        return self.vocab_size - 1 if self.max_tokens else None

    @property
    def n_state_tokens(self) -> int:
        if not self.state_dim:
            return 0
        return self.state_tokens if self.state_encoder == "mlp" else math.ceil(self.state_dim / self.state_chunk)

    @property
    def frames(self) -> dict[str, int]:
        """The camera frames the model reads, by observation key: for its image tokens and its perception stage."""
        p = self.perceive or {}
        return {k: s for k, s in (("image", self.image_size or p.get("image_size", 0)),
                                  ("wrist_image", self.wrist_size or p.get("wrist_size", 0))) if s}

    @property
    def n_image_tokens(self) -> int:
        return sum((s // self.patch) ** 2 for s in (self.image_size, self.wrist_size) if s)

    @property
    def perception(self) -> slice:
        """Prefix positions holding perception tokens (state, object and image tokens)."""
        return slice(self.instr_len, self.instr_len + self.n_state_tokens + self.object_slots + self.n_image_tokens)

    @property
    def visual(self) -> slice:
        """Prefix positions FastV prunes: the image tokens (pixels, as FastV prunes a VLM's patches), or every
        perception token when the model has no camera. A model with object and image tokens keeps its objects."""
        p = self.perception
        return slice(p.stop - self.n_image_tokens, p.stop) if self.n_image_tokens else p

    @property
    def cameras(self) -> dict[str, slice]:
        """Prefix positions of each camera's tokens, by observation key (what token reuse compares frame by frame)."""
        out, at = {}, self.instr_len + self.n_state_tokens + self.object_slots
        for key, size in (("image", self.image_size), ("wrist_image", self.wrist_size)):
            if size:
                out[key] = slice(at, at + (size // self.patch) ** 2)
                at = out[key].stop
        return out

    @property
    def prefix_len(self) -> int:
        return self.perception.stop + (1 if self.proprio_dim else 0)

    @property
    def max_len(self) -> int:
        return self.prefix_len + self.tokens_per_chunk

    @property
    def mask_id(self) -> int | None:
        """The mask token of a chunk-attention (discrete-diffusion) model: one more input id than the action bins."""
        return self.vocab_size if self.attention == "chunk" else None

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class KVCache:
    """Preallocated per-layer keys/values (B, H, max_len, Dh); `length` is the logical sequence length."""
    k: list[torch.Tensor]
    v: list[torch.Tensor]
    offset: list[int]              # per layer: prefix entries pruned (logical position - physical row)
    length: int = 0
    prefix_len: int = 0

    @property
    def batch(self) -> int:
        return self.k[0].shape[0]


@dataclass
class InstructionKV:
    """Per-layer keys/values of the instruction tokens (B, H, instr_len, Dh) and the tokens they encode."""
    k: list[torch.Tensor]
    v: list[torch.Tensor]
    instruction: torch.Tensor      # (B, instr_len): checked against the prefix's, so a stale cache cannot pass


@lru_cache(maxsize=256)
def block_mask(T: int, p0: int, device: torch.device) -> torch.Tensor:
    """(T, p0+T) bool: a T-token block on top of p0 cached rows sees all of them and itself causally. Cached: the
    same few shapes recur at every call, and building the mask is two tensor ops per layer otherwise."""
    return torch.ones(T, p0 + T, dtype=torch.bool, device=device).tril(diagonal=p0)


# The FastV hook of prefill: (K, select) where layers >= K see only the kept tokens and `select` maps the attention
# of the last prefix token at layer K-1, averaged over heads (B, S), to the sorted positions to keep (B, S').
Prune = tuple[int, Callable[[torch.Tensor], torch.Tensor]]


class Block(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d, self.h = cfg.d_model, cfg.n_heads
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv, self.proj = nn.Linear(d, 3 * d), nn.Linear(d, d)
        self.ff = nn.Sequential(nn.Linear(d, cfg.ff_mult * d), nn.GELU(), nn.Linear(cfg.ff_mult * d, d))
        self.dropout = cfg.dropout

    def forward(self, x, cache: KVCache | None, layer: int, start: int, want_last_attn: bool = False,
                rows: tuple[torch.Tensor, torch.Tensor] | None = None, attn_mask: torch.Tensor | None = None):
        """`rows` = (positions (T,), mask (T, S)): x holds those scattered prefix positions (token reuse,
        TokenModel.prefill_reuse); their keys and values are written in place and the mask lets each attend to every
        cached row up to its own position. `attn_mask` ((T, S) or (B, 1, T, S) bool, S = the rows attended: cached +
        own) replaces the causal rule: a chunk-attention model's (models/attention.py)."""
        # F.* on the modules' own parameters rather than module calls: the same kernels (bit-identical), without
        # nn.Module.__call__'s bookkeeping, which is a visible share of a 1-token step of a model this small
        B, T, D = x.shape
        ln1, ln2, ff_in, ff_out = self.ln1, self.ln2, self.ff[0], self.ff[2]
        h = F.layer_norm(x, ln1.normalized_shape, ln1.weight, ln1.bias, ln1.eps)
        q, k, v = F.linear(h, self.qkv.weight, self.qkv.bias).view(B, T, 3, self.h, D // self.h).permute(2, 0, 3, 1, 4)
        if rows is not None:
            pos, mask = rows
            cache.k[layer][:, :, pos] = k
            cache.v[layer][:, :, pos] = v
            S = mask.shape[1]
            keys, vals, p0 = cache.k[layer][:, :, :S], cache.v[layer][:, :, :S], -1
        elif cache is None:                                # training: one causal pass, no cache
            keys, vals, p0 = k, v, 0
        else:
            p0 = start - cache.offset[layer]               # physical row of the block's first token
            cache.k[layer][:, :, p0:p0 + T] = k
            cache.v[layer][:, :, p0:p0 + T] = v
            keys, vals = cache.k[layer][:, :, :p0 + T], cache.v[layer][:, :, :p0 + T]
        if attn_mask is not None:
            mask, causal = attn_mask, False
        elif rows is not None:
            causal = False
        elif T == 1:
            mask, causal = None, False
        elif p0 == 0:
            mask, causal = None, True
        else:                                              # block on top of a cache: all of the cache + causal block
            mask, causal = block_mask(T, p0, x.device), False
        drop = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, keys, vals, attn_mask=mask, is_causal=causal, dropout_p=drop)
        last_attn = None
        if want_last_attn:                                 # FastV's ranking signal; the output above is unchanged
            s = (q[:, :, -1:] @ keys.transpose(-1, -2)) / math.sqrt(q.shape[-1])
            last_attn = s.softmax(-1).mean(1).squeeze(1)   # (B, S)
        y = F.linear(y.transpose(1, 2).reshape(B, T, D), self.proj.weight, self.proj.bias)
        x = x + (F.dropout(y, drop, True) if drop else y)
        h = F.layer_norm(x, ln2.normalized_shape, ln2.weight, ln2.bias, ln2.eps)
        y = F.linear(F.gelu(F.linear(h, ff_in.weight, ff_in.bias)), ff_out.weight, ff_out.bias)
        x = x + (F.dropout(y, drop, True) if drop else y)
        return x, last_attn


IMAGE_ENCODERS = ("linear", "conv")
ATTENTIONS = ("causal", "chunk")


class ConvStem(nn.Module):
    """(B, 3, H, W) in [-1, 1] -> (B, (H/stride)^2, d) tokens, row-major over the feature map, as the linear patches
    are: a 4 x 4 stride-4 patchify convolution to 32 channels (ConvNeXt's stem), then 3 x 3 convolutions of stride 2
    doubling the width (at most d) up to the stride, and a 1 x 1 projection, so each token sees its patch and a ring
    around it, and the tokens keep their place in the image for pruning. The patchify stem instead of stride-2 3 x 3
    convolutions from full resolution: at 128 px and stride 16 it costs 12 M multiply-adds per frame instead of 51 M
    (measured: the earlier stem was 85% of a training step on this CPU), and a 4 x 4 patch keeps a 5-pixel object."""

    def __init__(self, stride: int, d: int):
        super().__init__()
        n = int(math.log2(stride))
        if 2 ** n != stride or n < 1:
            raise ValueError(f"the conv image encoder needs a patch that is a power of 2 (2, 4, 8, 16), not {stride}")
        k = min(4, stride)
        layers, width = [nn.Conv2d(3, 32, k, stride=k), nn.GELU()], 32
        for _ in range(n - int(math.log2(k))):
            layers += [nn.Conv2d(width, min(2 * width, max(d, 32)), 3, stride=2, padding=1), nn.GELU()]
            width = min(2 * width, max(d, 32))
        self.convs = nn.Sequential(*layers)
        self.proj = nn.Conv2d(width, d, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.convs(x)).flatten(2).transpose(1, 2)


class TokenModel(nn.Module):
    """Implements the contract: prefill / forward / truncate / select, vocab_size, tokens_per_chunk."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.instr_emb = nn.Embedding(cfg.instr_vocab, d)
        if cfg.attention not in ATTENTIONS:
            raise ValueError(f"unknown attention {cfg.attention!r}; valid: {', '.join(ATTENTIONS)}")
        # a chunk-attention model's inputs include its mask token, id vocab_size (its head still predicts bins only)
        self.action_emb = nn.Embedding(cfg.vocab_size + (cfg.attention == "chunk"), d)
        self.pos_emb = nn.Embedding(cfg.max_len, d)
        if cfg.state_dim:
            if cfg.state_encoder not in ("chunk", "mlp"):
                raise ValueError(f"unknown state_encoder {cfg.state_encoder!r}; valid: chunk, mlp")
            if cfg.state_encoder == "mlp":
                # Every token sees the whole state (as a vision encoder's patch tokens see the whole image), so
                # differences such as goal - hand are one linear map away instead of an attention pattern.
                self.state_mlp = nn.Sequential(nn.Linear(cfg.state_dim, 2 * d), nn.GELU(),
                                               nn.Linear(2 * d, cfg.n_state_tokens * d))
            else:
                # One projection per chunk: the chunks hold different quantities (hand, object, goal, ...).
                self.state_w = nn.Parameter(torch.randn(cfg.n_state_tokens, cfg.state_chunk, d) * 0.02)
                self.state_b = nn.Parameter(torch.zeros(cfg.n_state_tokens, d))
            self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
            self.register_buffer("state_std", torch.ones(cfg.state_dim))
        if cfg.object_slots:
            # The kind embedding lets an instruction word find its object by attention, whichever slot it sits in.
            self.object_in = nn.Linear(cfg.object_cols, d)
            self.object_kind = nn.Embedding(cfg.object_kinds, d)
            self.object_slot = nn.Parameter(torch.zeros(cfg.object_slots, d))
            self.register_buffer("objects_mean", torch.zeros(cfg.object_cols))
            self.register_buffer("objects_std", torch.ones(cfg.object_cols))
        if cfg.perceive:
            p = cfg.perceive
            if (cfg.object_slots, cfg.object_cols, cfg.proprio_dim) != (p["slots"], 12, 9):
                raise ValueError(f"a perception stage fills {p['slots']} object rows of 12 numbers from 9 proprio "
                                 f"values; valid: object_slots={p['slots']}, object_cols=12, proprio_dim=9 (got "
                                 f"{cfg.object_slots}, {cfg.object_cols}, {cfg.proprio_dim})")
            for key, size in (("image", cfg.image_size), ("wrist", cfg.wrist_size)):
                if size and size != p[f"{key}_size"]:
                    raise ValueError(f"{key}_size {size}: the image tokens and the perception stage read the same "
                                     f"frames; valid: {p[f'{key}_size']}")
            self.perceive = ObjectPerception(p)
            # the perception stage's tasks as this model's instruction tokens (models.compose.with_perception
            # fills it)
            self.register_buffer("perceive_instr", torch.zeros(len(p["instructions"]), cfg.instr_len,
                                                                dtype=torch.long))
        if cfg.wrist_size and not cfg.image_size:
            raise ValueError("wrist_size: the wrist camera comes beside the agent view; valid: image_size > 0 too")
        for name, size in (("image", cfg.image_size), ("wrist", cfg.wrist_size)):
            if not size:
                continue
            if cfg.image_encoder not in IMAGE_ENCODERS:
                raise ValueError(f"unknown image_encoder {cfg.image_encoder!r}; valid: {', '.join(IMAGE_ENCODERS)}")
            if size % cfg.patch:
                raise ValueError(f"{name}_size {size} is not a multiple of patch {cfg.patch}")
            # one encoder per camera (the views differ); the agent view's keeps its former name `patch_in`
            if cfg.image_encoder == "linear":
                setattr(self, "patch_in" if name == "image" else "wrist_patch_in", nn.Linear(3 * cfg.patch ** 2, d))
            else:
                setattr(self, f"{name}_conv", ConvStem(cfg.patch, d))
        if cfg.prev_action and not cfg.proprio_dim:
            raise ValueError("prev_action joins the proprio token; the model needs proprio_dim > 0")
        if cfg.proprio_dim:
            self.proprio_in = nn.Linear(cfg.proprio_dim + (cfg.action_dim if cfg.prev_action else 0), d)
            self.register_buffer("proprio_mean", torch.zeros(cfg.proprio_dim))
            self.register_buffer("proprio_std", torch.ones(cfg.proprio_dim))
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, cfg.vocab_size)
        self.apply(self._init)

    @staticmethod
    def _init(m):
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, std=0.02)
            if isinstance(m, nn.Linear) and m.bias is not None:
                nn.init.zeros_(m.bias)

    # -- contract -----------------------------------------------------------------------------------------------
    @property
    def vocab_size(self) -> int:
        return self.cfg.vocab_size

    @property
    def tokens_per_chunk(self) -> int:
        return self.cfg.tokens_per_chunk

    @property
    def n_layers(self) -> int:
        return self.cfg.n_layers

    @property
    def perception(self) -> slice:
        return self.cfg.perception

    @property
    def visual(self) -> slice:
        return self.cfg.visual

    @property
    def action_dim(self) -> int:
        """Tokens per action step (optional in the contract: a guess from the previous chunk's last step needs it)."""
        return self.cfg.action_dim

    @property
    def end_token(self) -> int | None:
        """Variable-length chunks (optional in the contract): the id that ends a chunk; tokens_per_chunk is then the
        most a chunk takes. None: every chunk is tokens_per_chunk tokens."""
        return self.cfg.end_token

    @torch.no_grad()
    def prefill(self, prefix: dict, prune: Prune | None = None) -> tuple[torch.Tensor, KVCache]:
        """Encode the prefix into a fresh cache; return (logits at the last prefix position (B, V), cache). With
        `prefix["instruction_kv"]` (from encode_instruction) only the observation tokens run through the layers."""
        logits, cache = self._encode(prefix, None, prune)
        return logits[:, -1], cache

    @torch.no_grad()
    def prefill_block(self, prefix: dict, tokens: torch.Tensor, block: int | None = None
                      ) -> tuple[torch.Tensor, KVCache]:
        """The prefix and action tokens (B, T) at positions P..P+T-1 in one forward call -> (logits (B, T+1, V) at
        positions P-1..P+T-1, the cache of length P+T with prefix_len P): prefill + forward(tokens, cache, P) fused.
        `block`: a chunk-attention model's block width among the action tokens (default: all of them, one block)."""
        return self._encode(prefix, tokens, None, block)

    # -- chunk attention (discrete diffusion) ---------------------------------------------------------------------
    @property
    def attention(self) -> str:
        return self.cfg.attention

    @property
    def mask_id(self) -> int | None:
        return self.cfg.mask_id

    def _action_mask(self, first: int, T: int, prefix_len: int, block: int | None):
        """The attention mask of T rows from physical row `first` of a chunk-attention model; None for a causal one
        (its own rule applies)."""
        if self.cfg.attention != "chunk":
            if block is not None:
                raise ValueError("block widths are for chunk-attention (discrete-diffusion) models; this one is causal")
            return None
        return chunk_mask(first, T, prefix_len, block or self.cfg.tokens_per_chunk, self.pos_emb.weight.device)

    @property
    def cameras(self) -> dict[str, slice]:
        return self.cfg.cameras

    @property
    def patch(self) -> int:
        return self.cfg.patch

    @torch.no_grad()
    def prefill_reuse(self, prefix: dict, reference: KVCache, rows: torch.Tensor) -> tuple[torch.Tensor, KVCache]:
        """Token reuse across calls (VLA-Cache's idea): a prefill that runs only the prefix positions `rows` (sorted,
        ending at the last prefix position) through the layers and takes every other position's keys and values, at
        every layer, from `reference` (an earlier prefill's cache of the same layout). Exact when every reused
        position precedes the first position whose input changed (under causal attention nothing before it can
        differ); an approximation after it: a reused token's keys and values were computed on the inputs of its
        earlier call. -> (logits at the last prefix position (B, V), a new cache; `reference` is left unchanged)."""
        c, P = self.cfg, self.cfg.prefix_len
        rows = torch.as_tensor(rows, dtype=torch.long, device=self.pos_emb.weight.device)
        ordered = rows.ndim == 1 and len(rows) and not bool((rows.diff() <= 0).any())
        if not ordered or int(rows[0]) < 0 or int(rows[-1]) != P - 1:
            raise ValueError(f"rows must be sorted distinct prefix positions ending at the last one ({P - 1}); "
                             f"got {rows.tolist()}")
        if reference.prefix_len != P or any(reference.offset):
            raise ValueError("reference must be a full (unpruned) prefill cache of this model's prefix "
                             f"(prefix_len {P}); got prefix_len {reference.prefix_len}, offsets {reference.offset}")
        x = self.embed_prefix(prefix)                          # every position (the instruction's is a lookup)
        B = x.shape[0]
        if reference.batch != B:
            raise ValueError(f"reference holds {reference.batch} batch rows, the prefix {B}")
        cache = self.new_cache(B, x.dtype, x.device)
        for i in range(c.n_layers):
            cache.k[i][:, :, :P] = reference.k[i][:, :, :P]
            cache.v[i][:, :, :P] = reference.v[i][:, :, :P]
        x = x[:, rows]
        mask = torch.arange(P, device=rows.device)[None] <= rows[:, None]      # causal by position, once per call
        for i, blk in enumerate(self.blocks):
            x, _ = blk(x, cache, i, 0, rows=(rows, mask))
        cache.length = cache.prefix_len = P
        return self.head(self.ln_f(x[:, -1])), cache

    @torch.no_grad()
    def encode_instruction(self, instruction: torch.Tensor) -> InstructionKV:
        """Keys and values of the instruction (B, instr_len) at every layer, for `prefix["instruction_kv"]`."""
        instr = torch.as_tensor(instruction)
        B, L = instr.shape
        if L != self.cfg.instr_len:
            raise ValueError(f"instruction has {L} tokens, model expects {self.cfg.instr_len}")
        if self.cfg.prefix_len == L:
            raise ValueError("nothing follows the instruction in this model's prefix: there is no prefill to shorten")
        x = self.instr_emb(instr) + self.pos_emb.weight[:L]
        cache = self.new_cache(B, x.dtype, x.device)
        for i, blk in enumerate(self.blocks):
            x, _ = blk(x, cache, i, 0)
        return InstructionKV([k[:, :, :L].clone() for k in cache.k], [v[:, :, :L].clone() for v in cache.v],
                             instr.clone())

    def _encode(self, prefix: dict, tokens: torch.Tensor | None, prune: Prune | None, block: int | None = None):
        """The prefix (after the cached instruction, if given) and optionally action tokens through the layers."""
        ikv = prefix.get("instruction_kv")
        x = self.embed_prefix(prefix, instruction=ikv is None)
        B, D = x.shape[0], x.shape[-1]
        L0 = 0 if ikv is None else self.cfg.instr_len       # rows already known: the instruction's
        S = L0 + x.shape[1]
        cache = self.new_cache(B, x.dtype, x.device)
        if ikv is not None:
            if ikv.k[0].shape[0] != B or not torch.equal(ikv.instruction, prefix["instruction"]):
                raise ValueError("prefix['instruction_kv'] was encoded from another instruction (or batch) than "
                                 "prefix['instruction']; encode it again with encode_instruction")
            for i in range(self.n_layers):
                cache.k[i][:, :, :L0] = ikv.k[i]
                cache.v[i][:, :, :L0] = ikv.v[i]
        T = 0 if tokens is None else tokens.shape[1]
        if T:
            if S + T > self.cfg.max_len:
                raise ValueError(f"positions up to {S + T} exceed the model's max_len {self.cfg.max_len}")
            x = torch.cat([x, self.action_emb(tokens) + self.pos_emb.weight[S:S + T]], 1)
        k_layer, select = prune if prune is not None else (-1, None)
        if prune is not None and not 1 <= k_layer < self.n_layers:
            raise ValueError(f"prune layer {k_layer} outside 1..{self.n_layers - 1}")
        if prune is not None and T:
            raise ValueError("prune is a prefill option; it cannot be combined with an action block")
        last_attn = None
        # a chunk-attention model's action rows see each other (the prefix rows stay causal)
        mask = self._action_mask(L0, S - L0 + T, S, block) if T else None
        for i, blk in enumerate(self.blocks):
            if i == k_layer:
                keep = select(last_attn)                        # (B, S') sorted original positions
                if L0 and not torch.equal(keep[:, :L0], torch.arange(L0, device=keep.device).expand(B, -1)):
                    raise ValueError("pruning may not drop instruction tokens when their keys and values are cached")
                x = x.gather(1, (keep[:, L0:] - L0).unsqueeze(-1).expand(-1, -1, D))
                for j in range(i, self.n_layers):
                    cache.offset[j] = S - keep.shape[1]
            want = i == k_layer - 1
            x, last_attn = blk(x, cache, i, L0 + cache.offset[i], want_last_attn=want,  # physical row L0
                               attn_mask=mask)
        cache.length, cache.prefix_len = S + T, S
        return self.head(self.ln_f(x[:, -(T + 1):])), cache

    @torch.no_grad()
    def forward(self, tokens: torch.Tensor, state: KVCache, start: int, block: int | None = None) -> torch.Tensor:
        """Run action tokens (B, T) at positions start..start+T-1 on the cache (rolled back to `start`) -> (B, T, V).
        A chunk-attention model's tokens see the whole cache and each other (`block`: block-causal among them, in
        blocks of that many tokens counted from the first action position)."""
        T = tokens.shape[1]
        if start > state.length or start < state.prefix_len:
            raise ValueError(f"start {start} must lie in [prefix_len={state.prefix_len}, cache length={state.length}]")
        if start + T > self.cfg.max_len:
            raise ValueError(f"positions up to {start + T} exceed the model's max_len {self.cfg.max_len}")
        x = self.action_emb(tokens) + self.pos_emb.weight[start:start + T]
        masks = {}
        for i, blk in enumerate(self.blocks):
            off = state.offset[i]              # FastV: physical rows = logical - offset (prefix rows dropped)
            if off not in masks:
                masks[off] = self._action_mask(start - off, T, state.prefix_len - off, block) if T > 1 else None
            x, _ = blk(x, state, i, start, attn_mask=masks[off])
        state.length = start + T
        return self.head(self.ln_f(x))

    @staticmethod
    def truncate(state: KVCache, length: int) -> KVCache:
        if not state.prefix_len <= length <= state.length:
            raise ValueError(f"cannot truncate to {length}: valid {state.prefix_len}..{state.length}")
        state.length = length                # rows beyond `length` are overwritten by the next forward
        return state

    @staticmethod
    def select(state: KVCache, rows: torch.Tensor) -> KVCache:
        """A cache holding only batch rows `rows` (a copy): lets Jacobi drop converged elements from the batch."""
        return KVCache([k.index_select(0, rows) for k in state.k], [v.index_select(0, rows) for v in state.v],
                       list(state.offset), state.length, state.prefix_len)

    @staticmethod
    def stack(states: list[KVCache]) -> KVCache:
        """One cache of the batch rows of `states` in order (the same layout and lengths): select's inverse."""
        a = states[0]
        if any(s.length != a.length or s.prefix_len != a.prefix_len or s.offset != a.offset for s in states):
            raise ValueError("caches to stack must have the same length, prefix_len and pruning offsets")
        return KVCache([torch.cat(k) for k in zip(*(s.k for s in states))],
                       [torch.cat(v) for v in zip(*(s.v for s in states))], list(a.offset), a.length, a.prefix_len)

    # -- internals ----------------------------------------------------------------------------------------------
    def new_cache(self, batch: int, dtype, device) -> KVCache:
        c = self.cfg
        shape = (batch, c.n_heads, c.max_len, c.d_model // c.n_heads)
        return KVCache([torch.empty(shape, dtype=dtype, device=device) for _ in range(c.n_layers)],
                       [torch.empty(shape, dtype=dtype, device=device) for _ in range(c.n_layers)],
                       [0] * c.n_layers)

    def _camera_tokens(self, key: str, img: torch.Tensor, size: int, dt) -> torch.Tensor:
        """(B, H, W, 3) uint8 frame -> (B, (size / patch)^2, d) tokens by that camera's encoder."""
        c, B, p = self.cfg, img.shape[0], self.cfg.patch
        if img.shape[1:3] != (size, size):
            raise ValueError(f"{key} is {tuple(img.shape[1:3])}, model expects {size}x{size}")
        x = img.to(dt) / 127.5 - 1.0
        if c.image_encoder == "conv":
            return getattr(self, "image_conv" if key == "image" else "wrist_conv")(x.permute(0, 3, 1, 2))
        x = x.view(B, size // p, p, size // p, p, 3).permute(0, 1, 3, 2, 4, 5)
        return (self.patch_in if key == "image" else self.wrist_patch_in)(x.reshape(B, -1, p * p * 3))

    def _perceived(self, prefix: dict) -> torch.Tensor:
        """Object rows read by the perception stage from the frames; its task is the instruction's."""
        instr = prefix["instruction"]
        hit = (instr[:, None, :] == self.perceive_instr[None]).all(-1)            # (B, tasks)
        if not hit.any(1).all():
            raise ValueError("instruction is not one of the perception stage's tasks; valid: "
                             f"{self.cfg.perceive['instructions']}")
        return self.perceive.rows(prefix["image"], prefix["wrist_image"], prefix["proprio"], hit.float().argmax(1))

    def embed_prefix(self, prefix: dict, instruction: bool = True) -> torch.Tensor:
        """Input embeddings of the prefix; `instruction=False`: of the positions after the instruction only."""
        c, dt = self.cfg, self.pos_emb.weight.dtype
        instr = prefix["instruction"]
        if instr.shape[1] != c.instr_len:
            raise ValueError(f"instruction has {instr.shape[1]} tokens, model expects {c.instr_len}")
        parts = [self.instr_emb(instr)] if instruction else []
        if c.state_dim:
            s = (prefix["state"].to(dt) - self.state_mean) / self.state_std
            if c.state_encoder == "mlp":
                parts.append(self.state_mlp(s).view(s.shape[0], c.n_state_tokens, c.d_model))
            else:
                pad = c.n_state_tokens * c.state_chunk - c.state_dim
                s = F.pad(s, (0, pad)).view(s.shape[0], c.n_state_tokens, c.state_chunk)
                parts.append(torch.einsum("btc,tcd->btd", s, self.state_w) + self.state_b)
        if c.object_slots:
            o = (self._perceived(prefix) if c.perceive else prefix["objects"]).to(dt)   # (B, slots, 1 + cols)
            if o.shape[1:] != (c.object_slots, 1 + c.object_cols):
                raise ValueError(f"objects is {tuple(o.shape[1:])}, model expects ({c.object_slots}, {1 + c.object_cols})")
            kind = o[..., 0].long()
            if kind.min() < 0 or kind.max() >= c.object_kinds:
                raise ValueError(f"object kind index outside 0..{c.object_kinds - 1}")
            x = (o[..., 1:] - self.objects_mean) / self.objects_std
            parts.append(self.object_in(x) + self.object_kind(kind) + self.object_slot)
        for key, size in (("image", c.image_size), ("wrist_image", c.wrist_size)):
            if size:
                parts.append(self._camera_tokens(key, prefix[key], size, dt))
        if c.proprio_dim:
            pr = (prefix["proprio"].to(dt) - self.proprio_mean) / self.proprio_std
            if c.prev_action:                                   # actions are already in [-1, 1]: not normalised
                pa = prefix["prev_action"].to(dt)
                if pa.shape[-1] != c.action_dim:
                    raise ValueError(f"prev_action has {pa.shape[-1]} values, model expects {c.action_dim}")
                pr = torch.cat([pr, pa], -1)
            parts.append(self.proprio_in(pr).unsqueeze(1))
        x = torch.cat(parts, 1)
        first = 0 if instruction else c.instr_len
        return x + self.pos_emb.weight[first:first + x.shape[1]]

    def forward_train(self, prefix: dict, actions: torch.Tensor, action_inputs: torch.Tensor | None = None,
                      hidden: bool = False):
        """Teacher-forced logits (B, n, V) for action tokens; position i is predicted from inputs before it.

        `action_inputs` (default: `actions`) are the tokens fed in, so consistency training can feed a Jacobi state Y
        and read the predictions at every position in one pass. `hidden`: also return the last layer's states of
        the perception tokens (B, n_perception, d), for a training-only auxiliary head (training/aux_objects.py).
        """
        inp = actions if action_inputs is None else action_inputs
        P = self.cfg.prefix_len
        n = inp.shape[1]
        x = torch.cat([self.embed_prefix(prefix), self.action_emb(inp[:, :-1]) + self.pos_emb.weight[P:P + n - 1]], 1)
        for i, blk in enumerate(self.blocks):
            x, _ = blk(x, None, i, 0)
        logits = self.head(self.ln_f(x[:, P - 1:]))
        return (logits, x[:, self.cfg.perception]) if hidden else logits

    def forward_masked(self, prefix: dict, inputs: torch.Tensor, block: int | torch.Tensor | None = None):
        """A chunk-attention model's training pass: the prefix and the action slots' inputs (B, n) (a bin, or mask_id
        where the token is hidden) in one pass -> logits (B, n, V), slot i's prediction of token i. `block`: the
        block width in tokens, one for all or a (B,) tensor (default: the whole chunk, one block)."""
        if self.cfg.attention != "chunk":
            raise ValueError("forward_masked is the training pass of a chunk-attention model; this one is causal")
        P, n = self.cfg.prefix_len, inputs.shape[1]
        x = torch.cat([self.embed_prefix(prefix), self.action_emb(inputs) + self.pos_emb.weight[P:P + n]], 1)
        w = torch.full((x.shape[0],), n, dtype=torch.long) if block is None else block
        mask = chunk_mask(0, P + n, P, w if isinstance(w, torch.Tensor) else torch.tensor([w]), x.device)
        for i, blk in enumerate(self.blocks):
            x, _ = blk(x, None, i, 0, attn_mask=mask)
        return self.head(self.ln_f(x[:, P:]))

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())
