"""Any `transformers` causal LM as the token model (the TokenModel contract of DESIGN.md), exactly.

Prefix, as in models/transformer.py: [instruction ids through the LM's own embeddings] [state_tokens perception
tokens: an MLP of the normalised state into the embedding space] [one proprio token, a linear map], given to the LM
as `inputs_embeds`. Positions are the LM's own (RoPE or learned), counted from the prefix's first token.

Action tokens follow OpenVLA (prismatic/vla/action_tokenizer.py): bin b in 0..255 is vocabulary id V - 1 - b, i.e.
OpenVLA's `V - d` with d = np.digitize(...) = b + 1 in 1..256, where V is the vocabulary without padding (`cfg.vocab`,
default the LM's vocab_size). Two action spaces:
- "bins" (default): the decoders see 256 tokens (the bins) and logits restricted to the 256 action ids;
- "vocab": the decoders see the whole vocabulary and argmax over it as OpenVLA's predict_action does; `to_bins`
  maps ids back to bins with OpenVLA's clip (a non-action id becomes an extreme bin) and counts the non-action ids.

Cache: a transformers DynamicCache, always holding exactly the accepted sequence. In 5.x positions and the causal
mask follow the cache length, so `forward(tokens, cache, start)` first crops the cache to `start`: crop(-k) removes
k tokens on 4.x and 5.x, while crop(0) empties the cache on 4.x, so it is never called with 0. Rows are selected by
batch index into a new cache.

FastV needs attention probabilities, which only eager attention returns (sdpa / flash do not): with `attn="eager"`
the last prefix token's head-averaged attention at layer K-1 is read by a hook on that layer's attention module,
layers >= K are masked from the pruned keys during the prefill (their hidden states are still computed: the wrapper
does not reach inside the LM's layer loop) and the pruned entries are then removed from those layers' caches, so
decoding attends to the kept tokens only. Other attention implementations are refused with the reason.

Chunk attention (`attention="chunk"`, a discrete-diffusion policy, models/attention.py): causal over the prefix,
bidirectional inside the action chunk (block-causal with `block`), given to the LM as a 4-D additive attention mask
built from `models.attention.chunk_mask`, the one rule, with explicit position ids. `HFTokenModel(cfg)` then builds
an `HFChunkModel`, which alone has `prefill_block`, `forward_masked` and `action_dim`. Its mask token is bin 256
(`mask_id`, what the decoders write into slots) and enters the LM as id V - 257, the OpenVLA mapping one bin further:
the id just below the action ids, which an LM built from scratch reserves by one more vocabulary row. Slot i predicts
token i; logits are over the 256 bins only (the whole-vocabulary action space is refused: there a slot's argmax could
be the mask id itself).
"""
from __future__ import annotations

import copy
import inspect
import json
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, ClassVar

import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from models.attention import chunk_mask
from models.tokenizers import N_BINS  # the action bins: the tokenizer's, the last N_BINS ids of the vocabulary

FAMILIES = ("llama", "qwen2", "gpt2")
ACTION_SPACES = ("bins", "vocab")
ATTN = ("sdpa", "eager")
ATTENTIONS = ("causal", "chunk")


@dataclass
class HFConfig:
    family: str = "llama"
    action_dim: int = 7
    chunk: int = 4
    instr_vocab: int = 1024        # instruction ids 0..instr_vocab-1 (our word-hash tokenizer) are LM ids as they are
    instr_len: int = 16
    state_dim: int = 0
    state_tokens: int = 8
    proprio_dim: int = 0
    # the LM's shape, used when it is built from scratch (a wrapped pretrained LM keeps its own)
    d_model: int = 128
    n_layers: int = 4
    n_heads: int = 4
    n_kv_heads: int = 0            # 0: as many as n_heads
    ff_dim: int = 256              # SwiGLU's 3 matrices of 128x256 ~ our GELU MLP's 2 of 128x384 (same parameters)
    extra_vocab: int = 0           # ids between the instruction ids and the action ids (a text vocabulary's stand-in)
    vocab: int = 0                 # V of the action mapping; 0: the LM's vocab_size (OpenVLA: 32000 of a padded 32064)
    max_positions: int = 512
    dropout: float = 0.0
    attn: str = "sdpa"
    suite: str = ""
    # causal (AR's family) or chunk: causal over the prefix, bidirectional inside the action chunk, with a mask token
    attention: str = "causal"
    # our perception inputs the HF wrapper does not take (kept so policy, data and synthetic code read one config)
    image_size: ClassVar[int] = 0
    wrist_size: ClassVar[int] = 0
    object_slots: ClassVar[int] = 0
    object_cols: ClassVar[int] = 0
    object_kinds: ClassVar[int] = 0
    prev_action: ClassVar[bool] = False

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise ValueError(f"unknown family {self.family!r}; valid: {', '.join(FAMILIES)}")
        if self.attn not in ATTN:
            raise ValueError(f"unknown attention {self.attn!r}; valid: {', '.join(ATTN)}")
        if self.attention not in ATTENTIONS:
            raise ValueError(f"unknown attention {self.attention!r}; valid: {', '.join(ATTENTIONS)}")

    @property
    def tokens_per_chunk(self) -> int:
        return self.action_dim * self.chunk

    @property
    def n_state_tokens(self) -> int:
        return self.state_tokens if self.state_dim else 0

    @property
    def perception(self) -> slice:
        return slice(self.instr_len, self.instr_len + self.n_state_tokens)

    @property
    def prefix_len(self) -> int:
        return self.perception.stop + (1 if self.proprio_dim else 0)

    @property
    def mask_id(self) -> int | None:
        """A chunk model's mask token in the decoders' token space: one past the bins (LM id V - 1 - N_BINS)."""
        return N_BINS if self.attention == "chunk" else None

    @property
    def lm_vocab(self) -> int:
        # a chunk model's mask id, V - 1 - N_BINS, is one more row between the text ids and the action ids
        return self.instr_vocab + self.extra_vocab + (self.attention == "chunk") + N_BINS

    def to_dict(self) -> dict:
        return asdict(self)


def lm_config(cfg: HFConfig):
    """The transformers config of an LM built from scratch (random weights; nothing is downloaded)."""
    import transformers as tf  # the optional [hf] extra: imported where an HF model is used
    common = dict(vocab_size=cfg.lm_vocab, bos_token_id=None, eos_token_id=None, pad_token_id=None)
    if cfg.family == "gpt2":
        return tf.GPT2Config(n_embd=cfg.d_model, n_layer=cfg.n_layers, n_head=cfg.n_heads, n_inner=cfg.ff_dim,
                             n_positions=cfg.max_positions, resid_pdrop=cfg.dropout, embd_pdrop=cfg.dropout,
                             attn_pdrop=cfg.dropout, **common)
    cls = tf.LlamaConfig if cfg.family == "llama" else tf.Qwen2Config
    return cls(hidden_size=cfg.d_model, num_hidden_layers=cfg.n_layers, num_attention_heads=cfg.n_heads,
               num_key_value_heads=cfg.n_kv_heads or cfg.n_heads, intermediate_size=cfg.ff_dim,
               max_position_embeddings=cfg.max_positions, attention_dropout=cfg.dropout, tie_word_embeddings=False,
               **common)


def build_lm(cfg: HFConfig, seed: int | None = 0):
    """Random weights from torch's global generator, seeded with `seed` first unless it is None (the caller seeded)."""
    from transformers import AutoModelForCausalLM  # the optional [hf] extra: imported where an HF model is used
    if seed is not None:
        torch.manual_seed(seed)
    return AutoModelForCausalLM.from_config(lm_config(cfg), attn_implementation=cfg.attn)


@dataclass
class HFCache:
    """The DynamicCache plus what the contract needs around it. `keep` (B, S') and `prune_layer` are FastV's: layers
    >= prune_layer hold only the kept prefix positions (sorted original positions) followed by the action tokens."""
    kv: Any
    prefix_len: int
    keep: torch.Tensor | None = None
    prune_layer: int = -1
    dropped: bool = True           # False: the pruned entries stay in the cache, masked (the reference in tests)

    @property
    def length(self) -> int:                   # layer 0 is never pruned (FastV's K >= 1): the logical length
        return self.kv.get_seq_length()

    @property
    def batch(self) -> int:
        return _layer_kv(self.kv, 0)[0].shape[0]


def _layer_kv(kv, i: int):
    """(keys, values) of layer i: `layers[i]` on 5.x, `key_cache[i]` on 4.x."""
    if hasattr(kv, "layers"):
        return kv.layers[i].keys, kv.layers[i].values
    return kv.key_cache[i], kv.value_cache[i]


def _set_layer_kv(kv, i: int, k: torch.Tensor, v: torch.Tensor) -> None:
    if hasattr(kv, "layers"):
        kv.layers[i].keys, kv.layers[i].values = k, v
    else:
        kv.key_cache[i], kv.value_cache[i] = k, v


def _n_cache_layers(kv) -> int:
    return len(kv.layers) if hasattr(kv, "layers") else len(kv.key_cache)


Prune = tuple[int, Any]


class HFTokenModel(nn.Module):
    """The TokenModel contract over `transformers.AutoModelForCausalLM` (module docstring)."""

    is_hf = True
    # FastV: remove the pruned entries from the deeper layers' caches (True), or keep them masked at every later
    # forward (False: the same tokens by construction, a reference for the gather in `_pruned_keys`)
    fastv_drop_entries = True

    def __new__(cls, cfg: HFConfig | None = None, *args, **kwargs):
        # the config picks the class, so every site that builds one from a config (training, checkpoints, random
        # models) gets the chunk model's capabilities, and a causal model keeps lacking them: decoders test for
        # prefill_block and action_dim with hasattr / getattr, and a causal model's decoding stays as it was
        chunk = cls is HFTokenModel and cfg is not None and cfg.attention == "chunk"
        return super().__new__(HFChunkModel if chunk else cls)

    def __init__(self, cfg: HFConfig, lm=None, action_space: str = "bins", seed: int | None = 0):
        super().__init__()
        self.cfg = cfg
        self.lm = lm if lm is not None else build_lm(cfg, seed)
        text = self.lm.config.get_text_config()
        self.V = cfg.vocab or text.vocab_size
        self.n_logits = self.lm.get_output_embeddings().weight.shape[0]    # padding included
        reserved = N_BINS + (cfg.mask_id is not None)                      # the action ids, and the mask's below them
        if cfg.instr_vocab + reserved > self.V:
            raise ValueError(f"instruction ids 0..{cfg.instr_vocab - 1} overlap the action ids {self.V - N_BINS}.."
                             f"{self.V - 1}{' or the mask id ' + str(self.V - reserved) if reserved > N_BINS else ''}"
                             f"; valid: a vocabulary of at least instr_vocab + {reserved} ids")
        self.action_space = action_space
        d = self.lm.get_input_embeddings().embedding_dim
        self.d = d
        if cfg.state_dim:   # every perception token sees the whole state (as our "mlp" state encoder)
            self.state_mlp = nn.Sequential(nn.Linear(cfg.state_dim, 2 * d), nn.GELU(),
                                           nn.Linear(2 * d, cfg.state_tokens * d))
            self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
            self.register_buffer("state_std", torch.ones(cfg.state_dim))
        if cfg.proprio_dim:
            self.proprio_in = nn.Linear(cfg.proprio_dim, d)
            self.register_buffer("proprio_mean", torch.zeros(cfg.proprio_dim))
            self.register_buffer("proprio_std", torch.ones(cfg.proprio_dim))
        g = None if seed is None else torch.Generator().manual_seed(seed + 1)
        for name, m in self.named_children():          # the projector starts at the embeddings' scale
            if name != "lm":
                for p in m.parameters():
                    if p.dim() > 1:
                        p.data.normal_(0.0, 0.02, generator=g)
                    else:
                        p.data.zero_()
        # 5.x renamed past_key_values to cache (the old name warns until its removal)
        self._cache_kw = "cache" if "cache" in inspect.signature(self.lm.forward).parameters else "past_key_values"

    # -- contract -----------------------------------------------------------------------------------------------
    @property
    def action_space(self) -> str:
        return self._action_space

    @action_space.setter
    def action_space(self, v: str) -> None:
        if v not in ACTION_SPACES:
            raise ValueError(f"unknown action space {v!r}; valid: {', '.join(ACTION_SPACES)}")
        if v != "bins" and self.cfg.attention == "chunk":
            raise ValueError(f"action space {v!r}: a chunk-attention model's slots are filled by argmaxes over the "
                             "decoders' token space, and the whole vocabulary holds the mask id itself; valid: bins")
        self._action_space = v

    @property
    def vocab_size(self) -> int:
        return N_BINS if self.action_space == "bins" else self.n_logits

    @property
    def tokens_per_chunk(self) -> int:
        return self.cfg.tokens_per_chunk

    @property
    def n_layers(self) -> int:
        return self.lm.config.get_text_config().num_hidden_layers

    @property
    def perception(self) -> slice:
        return self.cfg.perception

    @property
    def attention(self) -> str:
        """causal or chunk: which decoders this model takes (decoders/base.py check_model refuses the other kind)."""
        return self.cfg.attention

    @property
    def mask_id(self) -> int | None:
        return self.cfg.mask_id

    @torch.no_grad()
    def prefill(self, prefix: dict, prune: Prune | None = None) -> tuple[torch.Tensor, HFCache]:
        """Encode the prefix into a fresh cache; -> (logits at the last prefix position (B, vocab_size), cache)."""
        x = self.embed_prefix(prefix)
        kv = self._new_kv()
        if prune is not None:
            return self._prefill_pruned(x, kv, *prune)
        S = x.shape[1]
        out = self._lm(kv, inputs_embeds=x, logits_to_keep=1, **self._mask_kw(0, S, S, None))
        return self._token_logits(out.logits[:, -1]), HFCache(kv, S)

    @torch.no_grad()
    def forward(self, tokens: torch.Tensor, state: HFCache, start: int, block: int | None = None) -> torch.Tensor:
        """Tokens (B, T) at positions start..start+T-1 on the cache rolled back to `start` -> logits (B, T, vocab).
        A chunk model's tokens see the whole cache and each other (`block`: block-causal among them, in blocks of
        that many tokens counted from the first action position); a causal model refuses `block`."""
        T = tokens.shape[1]
        if start > state.length or start < state.prefix_len:
            raise ValueError(f"start {start} must lie in [prefix_len={state.prefix_len}, cache length={state.length}]")
        if start + T > self.max_positions:
            raise ValueError(f"positions up to {start + T} exceed the LM's {self.max_positions} positions")
        self.truncate(state, start)
        ids = self._ids(tokens)
        mask = self._mask_kw(start, T, state.prefix_len, block)    # {} for a causal model: the LM's own mask
        if state.keep is None:
            out = self._lm(state.kv, input_ids=ids, **mask)
        else:
            with self._pruned_keys(state):
                out = self._lm(state.kv, input_ids=ids)
        return self._token_logits(out.logits)

    @staticmethod
    def truncate(state: HFCache, length: int) -> HFCache:
        cur = state.length
        if not state.prefix_len <= length <= cur:
            raise ValueError(f"cannot truncate to {length}: valid {state.prefix_len}..{cur}")
        if length < cur:                   # never crop(0): on transformers 4.x it empties the whole cache
            state.kv.crop(length - cur)
        return state

    @staticmethod
    def select(state: HFCache, rows: torch.Tensor) -> HFCache:
        """A new cache holding only batch rows `rows` (Jacobi drops converged elements from the batch)."""
        from transformers import DynamicCache  # the optional [hf] extra: imported where an HF model is used
        kv = state.kv
        if hasattr(kv, "layers"):
            new = DynamicCache(ddp_cache_data=[tuple(t.index_select(0, rows) for t in _layer_kv(kv, i))
                                               for i in range(_n_cache_layers(kv))])
        else:                                               # 4.x
            new = copy.deepcopy(kv)
            new.batch_select_indices(rows)
        keep = None if state.keep is None else state.keep.index_select(0, rows)
        return HFCache(new, state.prefix_len, keep, state.prune_layer, state.dropped)

    # -- action ids -----------------------------------------------------------------------------------------------
    def bins_to_ids(self, bins: torch.Tensor) -> torch.Tensor:
        return self.V - 1 - bins

    def to_bins(self, tokens: torch.Tensor) -> tuple[torch.Tensor, int]:
        """Decoded tokens -> (bins (B, n), number of non-action ids among them). "vocab" applies OpenVLA's decode:
        bin = clip(V - 1 - id, 0, 255), so a text id (below the action ids) becomes the highest bin."""
        if self.action_space == "bins":
            return tokens, 0
        non_action = int(((tokens < self.V - N_BINS) | (tokens >= self.V)).sum())
        return (self.V - 1 - tokens).clamp(0, N_BINS - 1), non_action

    def _ids(self, tokens: torch.Tensor) -> torch.Tensor:
        if self.action_space == "bins":
            top = N_BINS + (self.mask_id is not None)          # a chunk model's mask, bin N_BINS -> id V - 1 - N_BINS
            if tokens.numel() and (tokens.min() < 0 or tokens.max() >= top):
                raise ValueError(f"action tokens must be bins in [0, {N_BINS})"
                                 + (f" or the mask id {N_BINS}" if top > N_BINS else ""))
            return self.bins_to_ids(tokens)
        return tokens

    def _token_logits(self, logits: torch.Tensor) -> torch.Tensor:
        """Full-vocabulary logits -> the decoders' token space (bins: column b is id V-1-b)."""
        if self.action_space == "bins":
            return logits[..., self.V - N_BINS:self.V].flip(-1)
        return logits

    # -- internals ----------------------------------------------------------------------------------------------
    @property
    def max_positions(self) -> int:
        text = self.lm.config.get_text_config()
        return getattr(text, "max_position_embeddings", None) or getattr(text, "n_positions", 10**9)

    def _new_kv(self):
        from transformers import DynamicCache  # the optional [hf] extra: imported where an HF model is used
        kv = DynamicCache(config=self.lm.config)
        if any(getattr(layer, "is_sliding", False) for layer in getattr(kv, "layers", [])):
            raise ValueError("this LM has sliding-window cache layers, which cannot be rolled back exactly; "
                             "valid: full-attention LMs (llama, qwen2 without sliding window, gpt2, ...)")
        return kv

    def _lm(self, kv, **kw):
        return self.lm(**{self._cache_kw: kv}, use_cache=True, **kw)

    def _mask_kw(self, first: int, rows: int, prefix_len: int, block: int | None) -> dict:
        """Extra LM arguments for `rows` positions from `first`: none for a causal model (the LM's own mask)."""
        if block is not None:
            raise ValueError("block widths are for chunk-attention (discrete-diffusion) models; this one is causal")
        return {}

    def embed_prefix(self, prefix: dict) -> torch.Tensor:
        c = self.cfg
        emb = self.lm.get_input_embeddings()
        dt = emb.weight.dtype
        instr = prefix["instruction"]
        if instr.shape[1] != c.instr_len:
            raise ValueError(f"instruction has {instr.shape[1]} tokens, model expects {c.instr_len}")
        parts = [emb(instr)]
        B = instr.shape[0]
        if c.state_dim:
            s = (prefix["state"].to(dt) - self.state_mean) / self.state_std
            parts.append(self.state_mlp(s).view(B, c.state_tokens, self.d))
        if c.proprio_dim:
            p = (prefix["proprio"].to(dt) - self.proprio_mean) / self.proprio_std
            parts.append(self.proprio_in(p).unsqueeze(1))
        return torch.cat(parts, 1)

    def forward_train(self, prefix: dict, actions: torch.Tensor, action_inputs: torch.Tensor | None = None):
        """Teacher-forced logits (B, n, 256) over the action bins (as models/transformer.py's forward_train)."""
        inp = actions if action_inputs is None else action_inputs
        P = self.cfg.prefix_len
        x = torch.cat([self.embed_prefix(prefix), self.lm.get_input_embeddings()(self.bins_to_ids(inp[:, :-1]))], 1)
        return self._action_head(self.lm.base_model(inputs_embeds=x, use_cache=False).last_hidden_state[:, P - 1:])

    def _action_head(self, h: torch.Tensor) -> torch.Tensor:
        """Last hidden states -> logits over the bins: only the 256 action rows of the head, a fifth of a training
        step's matmuls at our teacher's size (the base model's output is the head's input in llama, qwen2, gpt2)."""
        head = self.lm.get_output_embeddings()
        rows = slice(self.V - N_BINS, self.V)
        bias = None if getattr(head, "bias", None) is None else head.bias[rows].flip(0)
        return F.linear(h, head.weight[rows].flip(0), bias)

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # -- FastV ----------------------------------------------------------------------------------------------------
    def _attention_modules(self) -> dict[int, nn.Module]:
        """Self-attention module of every layer, by layer index (how transformers' attention modules are named)."""
        mods = {m.layer_idx: m for m in self.lm.modules()
                if type(m).__name__.endswith("Attention") and isinstance(getattr(m, "layer_idx", None), int)}
        if sorted(mods) != list(range(self.n_layers)):
            raise ValueError(f"FastV: cannot find one attention module per layer in {type(self.lm).__name__}; "
                             f"valid: LMs whose attention modules carry layer_idx (llama, qwen2, gpt2)")
        return mods

    def _check_fastv(self, k: int) -> None:
        impl = self.lm.config._attn_implementation
        if impl != "eager":
            raise ValueError(f"FastV ranks tokens by attention probabilities, which {impl!r} attention does not "
                             "return; valid: an HF model built or loaded with attn='eager'")
        if not 1 <= k < self.n_layers:
            raise ValueError(f"prune layer {k} outside 1..{self.n_layers - 1}")

    def _prefill_pruned(self, x, kv, k: int, select) -> tuple[torch.Tensor, HFCache]:
        self._check_fastv(k)
        mods, S, got = self._attention_modules(), x.shape[1], {}

        def rank(mod, args, out):                 # layer K-1: the last prefix token's attention, head-averaged
            got["keep"] = select(out[1][:, :, -1].float().mean(1))

        def drop_keys(mod, args, kwargs):          # layers >= K: pruned prefix tokens are nobody's keys
            m = kwargs.get("attention_mask")
            kwargs["attention_mask"] = _mask_pruned(_causal(x.shape[0], S, x.dtype, x.device) if m is None else m,
                                                    got["keep"], S)
            return args, kwargs

        hooks = [mods[k - 1].register_forward_hook(rank)]
        hooks += [mods[i].register_forward_pre_hook(drop_keys, with_kwargs=True) for i in range(k, self.n_layers)]
        try:
            out = self._lm(kv, inputs_embeds=x, logits_to_keep=0)
        finally:
            for h in hooks:
                h.remove()
        keep, drop = got["keep"], self.fastv_drop_entries
        for i in range(k, _n_cache_layers(kv) if drop else k):   # the pruned entries leave the deeper layers' caches
            kk, vv = _layer_kv(kv, i)
            idx = keep[:, None, :, None].expand(-1, kk.shape[1], -1, kk.shape[-1])
            _set_layer_kv(kv, i, kk.gather(2, idx), vv.gather(2, idx))
        last = keep[:, -1]                         # the last kept position predicts the first action token
        logits = out.logits[torch.arange(x.shape[0], device=x.device), last]
        return self._token_logits(logits), HFCache(kv, S, keep, k, drop)

    def _pruned_keys(self, state: HFCache):
        """While decoding on a FastV cache: layers >= K see the mask's columns of the kept prefix positions and of
        every action position (the mask is built for the unpruned length of layer 0)."""
        mods, S, keep = self._attention_modules(), state.prefix_len, state.keep

        def gather_cols(mod, args, kwargs):
            m = kwargs.get("attention_mask")
            if m is None and not state.dropped:
                raise ValueError("FastV with masked entries needs a materialised mask; valid: eager attention")
            if m is not None and state.dropped:     # None: attend to every key the layer holds (kept + actions)
                B = keep.shape[0]
                rest = torch.arange(S, m.shape[-1], device=keep.device).expand(B, -1)
                cols = torch.cat([keep, rest], 1)[:, None, None, :].expand(-1, m.shape[1], m.shape[2], -1)
                kwargs["attention_mask"] = m.expand(B, -1, -1, -1).gather(-1, cols)
            elif m is not None:
                kwargs["attention_mask"] = _mask_pruned(m, keep, S)
            return args, kwargs
        return _Hooks([mods[i].register_forward_pre_hook(gather_cols, with_kwargs=True)
                       for i in range(state.prune_layer, self.n_layers)])


class HFChunkModel(HFTokenModel):
    """A chunk-attention (discrete-diffusion) token model over an HF LM (module docstring); `HFTokenModel(cfg)` builds
    one when cfg.attention == "chunk".

    The mask reaches the LM as its 4-D attention mask (transformers 5.27, files under transformers/):
    `create_causal_mask` returns a 4-D mask as it is, cache or not (masking_utils.py:828-830,
    `_preprocess_mask_arguments`), and LlamaModel (models/llama/modeling_llama.py:382), Qwen2Model
    (models/qwen2/modeling_qwen2.py:361-372) and GPT2Model (models/gpt2/modeling_gpt2.py:583) hand it to every layer.
    It is additive (0 seen, the dtype's minimum hidden), not boolean: eager attention adds it to the scores
    (modeling_llama.py:194-195, modeling_gpt2.py:61-62), sdpa passes it to F.scaled_dot_product_attention as
    attn_mask with is_causal off since a mask is given (integrations/sdpa_attention.py:149, 184-190), and 4.x's
    `_update_causal_mask` took a custom 4-D mask only in that form ("inverted form with max==0"; untested here).
    Rows: the positions fed; columns: the cache, then those positions (a DynamicCache appends the new keys); one mask
    broadcast over the batch. Position ids are passed explicitly (the LMs' default is the same numbers, arange from
    the cache length: modeling_llama.py:377-380), so no position is ever read off a mask."""

    def __init__(self, cfg: HFConfig, lm=None, action_space: str = "bins", seed: int | None = 0):
        if cfg.attention != "chunk":
            raise ValueError(f"HFChunkModel needs attention='chunk', not {cfg.attention!r}; valid: HFTokenModel(cfg)")
        super().__init__(cfg, lm, action_space, seed)

    @property
    def action_dim(self) -> int:
        """Tokens per action step: block_diffusion's blocks are whole time steps."""
        return self.cfg.action_dim

    def _mask_kw(self, first: int, rows: int, prefix_len: int, block: int | None) -> dict:
        w = self.lm.get_input_embeddings().weight
        return {"attention_mask": _additive_chunk_mask(first, rows, prefix_len, block or self.tokens_per_chunk,
                                                       w.dtype, w.device),
                "position_ids": torch.arange(first, first + rows, device=w.device)[None]}

    @torch.no_grad()
    def prefill(self, prefix: dict, prune: Prune | None = None) -> tuple[torch.Tensor, HFCache]:
        if prune is not None:
            raise ValueError("FastV prunes the prefill of a causal (autoregressive) model; this one is chunk-attention")
        return super().prefill(prefix)

    @torch.no_grad()
    def prefill_block(self, prefix: dict, tokens: torch.Tensor, block: int | None = None
                      ) -> tuple[torch.Tensor, HFCache]:
        """The prefix and action tokens (B, T) (bins or mask_id) in one forward call -> (logits (B, T+1, 256) at
        positions P-1..P+T-1, the cache of length P+T with prefix_len P): prefill + forward(tokens, cache, P) fused."""
        x = self.embed_prefix(prefix)
        S, T = x.shape[1], tokens.shape[1]
        if S + T > self.max_positions:
            raise ValueError(f"positions up to {S + T} exceed the LM's {self.max_positions} positions")
        x = torch.cat([x, self.lm.get_input_embeddings()(self._ids(tokens))], 1)
        kv = self._new_kv()
        out = self._lm(kv, inputs_embeds=x, logits_to_keep=T + 1, **self._mask_kw(0, S + T, S, block))
        return self._token_logits(out.logits), HFCache(kv, S)

    def forward_masked(self, prefix: dict, inputs: torch.Tensor, block: int | torch.Tensor | None = None):
        """The training pass, as models/transformer.py's: the prefix and the slots' inputs (B, n) (a bin, or mask_id
        where the token is hidden) in one pass, no cache -> logits (B, n, 256), slot i's prediction of token i.
        `block`: the block width in tokens, one for all or a (B,) tensor (default: the whole chunk, one block)."""
        P, n = self.cfg.prefix_len, inputs.shape[1]
        x = torch.cat([self.embed_prefix(prefix), self.lm.get_input_embeddings()(self._ids(inputs))], 1)
        w = torch.full((x.shape[0],), n, dtype=torch.long) if block is None else block
        seen = chunk_mask(0, P + n, P, w if isinstance(w, torch.Tensor) else torch.tensor([w]), x.device)
        h = self.lm.base_model(inputs_embeds=x, attention_mask=_additive(seen, x.dtype), use_cache=False,
                               position_ids=torch.arange(P + n, device=x.device)[None]).last_hidden_state
        return self._action_head(h[:, P:])


def _additive(seen: torch.Tensor, dtype) -> torch.Tensor:
    """A boolean mask (True: attended) -> the additive one the LM's attention takes (0, or the dtype's minimum)."""
    return torch.zeros(seen.shape, dtype=dtype, device=seen.device).masked_fill(~seen, torch.finfo(dtype).min)


@lru_cache(maxsize=256)
def _additive_chunk_mask(first: int, rows: int, prefix_len: int, block: int, dtype, device) -> torch.Tensor:
    # the same few shapes recur at every call of a policy: built once each (never modified: the LM only reads it)
    return _additive(chunk_mask(first, rows, prefix_len, block, device), dtype)[None, None]


class _Hooks:
    """Context manager removing forward hooks on exit (also on an exception)."""

    def __init__(self, handles):
        self.handles = handles

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for h in self.handles:
            h.remove()


def _mask_pruned(m: torch.Tensor, keep: torch.Tensor, S: int) -> torch.Tensor:
    """An additive mask (b, 1, q, kv) with the prefix columns 0..S-1 not in `keep` (B, S') set to the minimum."""
    B = keep.shape[0]
    pruned = torch.ones(B, m.shape[-1], dtype=torch.bool, device=keep.device)
    pruned[:, S:] = False
    pruned.scatter_(1, keep, False)
    return m.expand(B, -1, -1, -1).masked_fill(pruned[:, None, None, :], torch.finfo(m.dtype).min)


def _causal(B: int, S: int, dtype, device) -> torch.Tensor:
    m = torch.zeros(B, 1, S, S, dtype=dtype, device=device)
    return m.masked_fill(torch.ones(S, S, dtype=torch.bool, device=device).triu(1), torch.finfo(dtype).min)


# -- random models, prefixes and checkpoints ----------------------------------------------------------------------
SIZES = {  # name -> LM shape, a Llama-2 vocabulary (32000) for the big ones; 1b is TinyLlama-1.1B's shape
    "tiny": dict(d_model=64, n_layers=2, n_heads=2, ff_dim=128, extra_vocab=0),
    "small": dict(d_model=128, n_layers=4, n_heads=4, ff_dim=256, extra_vocab=0),
    "100m": dict(d_model=640, n_layers=12, n_heads=10, ff_dim=1728, extra_vocab=32000 - 1024 - N_BINS),
    "1b": dict(d_model=2048, n_layers=22, n_heads=32, n_kv_heads=4, ff_dim=5632, extra_vocab=32000 - 1024 - N_BINS),
}


def random_hf_model(family: str = "llama", size: str = "tiny", seed: int = 0, dtype=torch.float32,
                    attn: str = "sdpa", weight_std: float | None = None, **overrides) -> HFTokenModel:
    """An HF token model with random weights (built from a config; nothing is downloaded). `weight_std` re-draws
    every matrix with that std (larger: less smooth, harder cases for exactness tests)."""
    if size not in SIZES:
        raise KeyError(f"unknown HF model size {size!r}; valid: {', '.join(SIZES)}")
    base = dict(state_dim=39, proprio_dim=4, action_dim=7, chunk=4, instr_len=16)
    cfg = HFConfig(**{**base, **SIZES[size], "family": family, "attn": attn, **overrides})
    model = HFTokenModel(cfg, seed=seed)
    if weight_std is not None:
        redraw_weights(model, weight_std, seed + 2)
    return model.to(dtype).eval()


@torch.no_grad()
def redraw_weights(module: nn.Module, std: float, seed: int) -> None:
    """Every matrix (and conv kernel) of `module` drawn again from N(0, std^2) by a generator seeded with `seed`; norms
    and biases keep their values. Shared by the random HF models here and in models/hf_vlm.py."""
    g = torch.Generator().manual_seed(seed)
    for p in module.parameters():
        if p.dim() > 1:
            p.copy_(torch.randn(p.shape, generator=g) * std)


HF_FORMAT = "vla-decode-bench/hf-checkpoint/v1"


def save_hf_checkpoint(path, model: HFTokenModel, action_tok, instr_tok, record: dict | None = None):
    """A folder: lm/ (the LM's own `save_pretrained`, loadable by AutoModelForCausalLM alone), projector.safetensors
    (perception projector and normalisation) and config.json (ours: format, config, tokenizers, record)."""

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    _quiet()
    model.lm.save_pretrained(path / "lm")
    proj = {k: v.detach().to(torch.float32).contiguous() for k, v in model.state_dict().items()
            if not k.startswith("lm.")}
    save_file(proj, str(path / "projector.safetensors"))
    cfg = {"format": HF_FORMAT, "model": model.cfg.to_dict(), "action_tokenizer": action_tok.state_dict(),
           "instruction_tokenizer": instr_tok.state_dict(), "record": record or {}}
    (path / "config.json").write_text(json.dumps(cfg, indent=2))
    return path


def _quiet():
    """No per-load / per-save progress bars from transformers in our logs and tables."""
    from transformers.utils import logging  # the optional [hf] extra: imported where an HF model is used
    logging.disable_progress_bar()


def load_hf_lm(path, cfg: HFConfig):
    from transformers import AutoModelForCausalLM  # the optional [hf] extra: imported where an HF model is used
    _quiet()
    return AutoModelForCausalLM.from_pretrained(str(path), attn_implementation=cfg.attn, local_files_only=True)


def load_hf_model(path, model_cfg: dict, attn: str | None = None) -> HFTokenModel:
    """The model of an HF checkpoint folder (config.json's "model" given); `attn` overrides the attention."""

    path = Path(path)
    cfg = HFConfig(**{**model_cfg, **({"attn": attn} if attn else {})})
    for f in (path / "lm" / "config.json", path / "projector.safetensors"):
        if not f.is_file():
            raise FileNotFoundError(f"HF checkpoint file missing: {f} (a folder holds config.json, lm/ and "
                                    "projector.safetensors; train one with `python -m training.train --arch llama`)")
    model = HFTokenModel(cfg, lm=load_hf_lm(path / "lm", cfg))
    missing, unexpected = model.load_state_dict(load_file(str(path / "projector.safetensors")), strict=False)
    missing = [k for k in missing if not k.startswith("lm.")]
    if missing or unexpected:
        raise ValueError(f"{path / 'projector.safetensors'} does not match config.json: missing {missing}, "
                         f"unexpected {unexpected}")
    return model
