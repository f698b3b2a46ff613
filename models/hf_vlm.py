"""Any `transformers` image-text-to-text model as the token model (the TokenModel contract of DESIGN.md), exactly:
the architectures VLAs are built on (OpenVLA: a LLaVA-style Prismatic on Llama 2; pi0-FAST: PaliGemma; SmolVLA:
SmolVLM; many 2025-26 VLAs: Qwen2.5-VL). models/hf.py's HFTokenModel does everything after the prefix embeddings:
action ids (OpenVLA's last 256 ids of the vocabulary, bins or whole-vocabulary action spaces), forward on a cache
rolled back to `start`, truncate / select, FastV's hooks (eager attention only, refused with the reason elsewhere).

Prefix: [instruction, instr_len ids] [the family's image block] [one separator id]. The instruction ids are our
InstructionTokenizer's (0..instr_vocab-1) used as LM ids as they are, as models/hf.py does: no pretrained tokenizer
can be downloaded, and a VLA's action ids never come from its text tokenizer anyway. The instruction comes first
(DESIGN.md: its keys and values then do not depend on the frame; OpenVLA puts its patches first): token reuse keeps
it. The separator ends the prefix with a text token, as OpenVLA's "Out:" and PaliGemma's "\\n" do, so the position
whose logits predict the first action is never an image token that FastV could prune.

The image block is what each family's own processor writes for one image (its placeholder rule), built from
`VLMConfig`'s sizes and checked at construction against the rule read from the transformers config:
- llava: image_token_id x (image_size / patch)^2 (the CLS feature dropped, vision_feature_select_strategy "default");
- paligemma: image_token_id x text_config.num_image_tokens, and its prefix-LM attention: image and prompt attend to
  each other (token_type_ids 0), action tokens causally;
- qwen2_vl, qwen2_5_vl: <|vision_start|> image_token_id x (grid_h * grid_w / merge^2) <|vision_end|>, with M-RoPE
  positions (get_rope_index's, passed explicitly at every call: the models' own fallback keeps rope_deltas on the
  module, which a cache rolled back or a batch selected would make stale);
- smolvlm, idefics3: <fake_token_around_image> <global-img> image_token_id x (image_size / patch)^2 / scale^2
  <fake_token_around_image> (pixel shuffle), one image without splitting.
The image processor is the family's own (CLIP, SigLIP, Qwen2-VL, SmolVLM, Idefics3), built from its defaults with our
sizes (the PIL backend: nothing downloaded, no torchvision needed); the image features are the model's own
`get_image_features`, scattered into the placeholders as its forward does. The camera frame is obs["image"]
(uint8 H x W x 3, square, `image_size` pixels; suites/libero_long renders it).

Token reuse (decoders/token_reuse.py): `cameras`, `patch` (frame pixels per image token side), `prefill_reuse`,
`stack`. A vision transformer attends over the whole frame, so every image token's input depends on every patch
(`global_cameras`: the exact mode then recomputes the whole camera when any patch changed), and the fixed text
tokens that open the image block depend on the instruction alone (`fixed_prefix`). PaliGemma refuses token reuse:
its bidirectional prefix makes even the instruction's keys depend on the frame.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import ClassVar

import torch

from models.hf import HFCache, HFTokenModel, _additive, _layer_kv, _n_cache_layers, _set_layer_kv, redraw_weights
from models.tokenizers import N_BINS

# reserved ids after the instruction ids: the image placeholder, the separator and the families' block tokens
IMAGE, SEP, VSTART, VEND, VIDEO, FAKE, GLOBAL = range(7)
SPECIALS = 8
ATTN = ("sdpa", "eager")


@dataclass(frozen=True)
class Family:
    """What differs between VLM families (module docstring): their config, processor and image block."""
    config: Callable            # (VLMConfig, text kwargs, vision kwargs) -> transformers config
    processor: Callable         # VLMConfig -> image processor
    count: Callable             # (transformers config, VLMConfig) -> image tokens per image, by the family's rule
    merge: int = 1              # patches merged per image token side (Qwen's merger, SmolVLM's pixel shuffle)
    lead: tuple = ()            # reserved ids before the placeholders, and after them
    tail: tuple = ()
    nested: bool = False        # the processor takes one list of images per sample
    mrope: bool = False         # 3-D rotary positions (Qwen2-VL)
    causal_prefix: bool = True  # False: the prefix attends bidirectionally (PaliGemma's prefix-LM)


def _tf():
    import transformers  # the optional [hf] extra: imported where a VLM is built
    return transformers


def _qwen_text(c, text, cls, vision_cfg):
    half = c.d_model // c.n_heads // 2
    t = half // 4                                     # Qwen2-VL-7B's head_dim 128: sections 16, 24, 24
    hw = (half - t) // 2
    rope = {"rope_type": "default", "rope_theta": 1e6, "mrope_section": [t, hw, half - t - hw]}
    return cls(text_config={**text, "rope_parameters": rope}, vision_config=vision_cfg, image_token_id=c.special(IMAGE),
               video_token_id=c.special(VIDEO), vision_start_token_id=c.special(VSTART),
               vision_end_token_id=c.special(VEND), tie_word_embeddings=False)


def _qwen2_vl(c, text, vision):
    v = dict(depth=vision["num_hidden_layers"], embed_dim=vision["hidden_size"], hidden_size=c.d_model,
             num_heads=vision["num_attention_heads"], mlp_ratio=vision["intermediate_size"] // vision["hidden_size"],
             patch_size=c.patch, spatial_merge_size=2, temporal_patch_size=2)
    return _qwen_text(c, text, _tf().Qwen2VLConfig, v)


def _qwen2_5_vl(c, text, vision):
    v = dict(depth=vision["num_hidden_layers"], hidden_size=vision["hidden_size"], out_hidden_size=c.d_model,
             intermediate_size=vision["intermediate_size"], num_heads=vision["num_attention_heads"],
             patch_size=c.patch, spatial_merge_size=2, temporal_patch_size=2, window_size=4 * c.patch,
             fullatt_block_indexes=[vision["num_hidden_layers"] - 1])   # windows of 2 x 2 tokens, the last block full
    return _qwen_text(c, text, _tf().Qwen2_5_VLConfig, v)


def _qwen_processor(c):
    return _tf().Qwen2VLImageProcessorPil(patch_size=c.patch, merge_size=2, temporal_patch_size=2,
                                          min_pixels=c.vision_size ** 2, max_pixels=c.vision_size ** 2)


def _shuffle_processor(name):
    def make(c):
        size = {"longest_edge": c.vision_size}
        return getattr(_tf(), name)(do_image_splitting=False, size=size, max_image_size=size)
    return make


def _shuffle_config(name):
    def make(c, text, vision):
        return getattr(_tf(), name)(vision_config=vision, text_config={"model_type": "llama", **text},
                                    image_token_id=c.special(IMAGE), scale_factor=2, tie_word_embeddings=False)
    return make


# Qwen2-VL's resolution is dynamic: its tokens follow the processor's grid at our vision_size, merged by the config's
# spatial_merge_size; SmolVLM / Idefics3's follow the tower's image_size, shuffled by scale_factor
QWEN = dict(processor=_qwen_processor, merge=2, lead=(VSTART,), tail=(VEND,), mrope=True,
            count=lambda tc, c: (c.vision_size // tc.vision_config.patch_size // tc.vision_config.spatial_merge_size)
            ** 2)
SHUFFLE = dict(merge=2, lead=(FAKE, GLOBAL), tail=(FAKE,), nested=True,
               count=lambda tc, c: (tc.vision_config.image_size // tc.vision_config.patch_size) ** 2
               // tc.scale_factor ** 2)

FAMILIES: dict[str, Family] = {
    "llava": Family(
        config=lambda c, text, vision: _tf().LlavaConfig(
            vision_config=_tf().CLIPVisionConfig(**vision), text_config=_tf().LlamaConfig(**text),
            image_token_id=c.special(IMAGE), vision_feature_select_strategy="default", tie_word_embeddings=False),
        processor=lambda c: _tf().CLIPImageProcessorPil(size={"shortest_edge": c.vision_size},
                                                        crop_size={"height": c.vision_size, "width": c.vision_size}),
        count=lambda tc, c: (tc.vision_config.image_size // tc.vision_config.patch_size) ** 2),
    "paligemma": Family(
        config=lambda c, text, vision: _tf().PaliGemmaConfig(
            vision_config=_tf().SiglipVisionConfig(**vision), text_config=_tf().GemmaConfig(**text),
            image_token_id=c.special(IMAGE), projection_dim=c.d_model, tie_word_embeddings=False),
        processor=lambda c: _tf().SiglipImageProcessorPil(size={"height": c.vision_size, "width": c.vision_size}),
        count=lambda tc, c: tc.text_config.num_image_tokens, causal_prefix=False),
    "qwen2_vl": Family(config=_qwen2_vl, **QWEN),
    "qwen2_5_vl": Family(config=_qwen2_5_vl, **QWEN),
    "smolvlm": Family(config=_shuffle_config("SmolVLMConfig"), processor=_shuffle_processor("SmolVLMImageProcessorPil"),
                      **SHUFFLE),
    "idefics3": Family(config=_shuffle_config("Idefics3Config"),
                       processor=_shuffle_processor("Idefics3ImageProcessorPil"), **SHUFFLE),
}


@dataclass
class VLMConfig:
    family: str = "llava"
    action_dim: int = 7
    chunk: int = 4
    instr_vocab: int = 1024
    instr_len: int = 16
    image_size: int = 64           # the camera frame's side in pixels (obs["image"]); the processor resizes it
    vision_size: int = 56          # the vision tower's input side
    patch: int = 7
    vision_d: int = 32
    vision_layers: int = 2
    vision_heads: int = 2
    vision_ff: int = 64
    d_model: int = 64
    n_layers: int = 2
    n_heads: int = 2
    n_kv_heads: int = 0            # 0: as many as n_heads
    ff_dim: int = 128
    extra_vocab: int = 0           # ids between the reserved ones and the action ids (a text vocabulary's stand-in)
    vocab: int = 0                 # V of the action mapping; 0: the LM's vocab_size
    max_positions: int = 1024
    attn: str = "sdpa"
    suite: str = ""
    # what models/hf.py, random prefixes and policies read, fixed for a VLM: a frame and an instruction, no state
    state_dim: ClassVar[int] = 0
    proprio_dim: ClassVar[int] = 0
    object_slots: ClassVar[int] = 0
    wrist_size: ClassVar[int] = 0
    prev_action: ClassVar[bool] = False
    attention: ClassVar[str] = "causal"
    mask_id: ClassVar[None] = None

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise ValueError(f"unknown VLM family {self.family!r}; valid: {', '.join(FAMILIES)}")
        if self.attn not in ATTN:
            raise ValueError(f"unknown attention {self.attn!r}; valid: {', '.join(ATTN)}")
        unit = self.patch * FAMILIES[self.family].merge
        if self.vision_size % unit:
            raise ValueError(f"vision_size {self.vision_size} for {self.family}: valid: a multiple of patch x merge "
                             f"= {unit}")
        if self.image_size % self.tokens_per_side:
            raise ValueError(f"image_size {self.image_size}: token reuse compares the frame in {self.tokens_per_side}"
                             f" x {self.tokens_per_side} patches, one per image token; valid: a multiple of "
                             f"{self.tokens_per_side}")

    @property
    def tokens_per_chunk(self) -> int:
        return self.action_dim * self.chunk

    @property
    def tokens_per_side(self) -> int:
        return self.vision_size // self.patch // FAMILIES[self.family].merge

    @property
    def n_image_tokens(self) -> int:
        return self.tokens_per_side ** 2

    @property
    def perception(self) -> slice:
        """The image placeholders' prefix positions."""
        start = self.instr_len + len(FAMILIES[self.family].lead)
        return slice(start, start + self.n_image_tokens)

    @property
    def prefix_len(self) -> int:
        return self.perception.stop + len(FAMILIES[self.family].tail) + 1

    @property
    def frames(self) -> dict[str, int]:
        return {"image": self.image_size}

    @property
    def lm_vocab(self) -> int:
        return self.instr_vocab + SPECIALS + self.extra_vocab + N_BINS

    def special(self, which: int) -> int:
        return self.instr_vocab + which

    def to_dict(self) -> dict:
        return asdict(self)


def vlm_config(cfg: VLMConfig):
    """The transformers config of a VLM built from scratch (random weights; nothing is downloaded)."""
    text = dict(vocab_size=cfg.lm_vocab, hidden_size=cfg.d_model, num_hidden_layers=cfg.n_layers,
                num_attention_heads=cfg.n_heads, num_key_value_heads=cfg.n_kv_heads or cfg.n_heads,
                head_dim=cfg.d_model // cfg.n_heads, intermediate_size=cfg.ff_dim,
                max_position_embeddings=cfg.max_positions, bos_token_id=None, eos_token_id=None, pad_token_id=None,
                tie_word_embeddings=False)
    vision = dict(hidden_size=cfg.vision_d, intermediate_size=cfg.vision_ff, num_hidden_layers=cfg.vision_layers,
                  num_attention_heads=cfg.vision_heads, image_size=cfg.vision_size, patch_size=cfg.patch)
    return FAMILIES[cfg.family].config(cfg, text, vision)


def build_vlm(cfg: VLMConfig, seed: int | None = 0, dtype=None):
    if seed is not None:
        torch.manual_seed(seed)
    return _tf().AutoModelForImageTextToText.from_config(vlm_config(cfg), attn_implementation=cfg.attn,
                                                         **({"dtype": dtype} if dtype is not None else {}))


class HFVLMModel(HFTokenModel):
    """The TokenModel contract over `transformers.AutoModelForImageTextToText` (module docstring)."""

    global_cameras = True          # decoders/token_reuse.py: a patch's change reaches every token of its camera

    def __init__(self, cfg: VLMConfig, vlm=None, action_space: str = "bins", seed: int | None = 0, dtype=None):
        super().__init__(cfg, lm=vlm if vlm is not None else build_vlm(cfg, seed, dtype), action_space=action_space,
                         seed=seed)
        self.family = FAMILIES[cfg.family]
        tc = self.lm.config
        rule = self.family.count(tc, cfg)
        if rule != cfg.n_image_tokens:
            raise ValueError(f"{type(self.lm).__name__}'s placeholder rule gives {rule} image tokens, the config "
                             f"{cfg.n_image_tokens}; valid: a VLMConfig of the model's vision_size and patch")
        self.image_id = tc.image_token_id
        self.processor = self.family.processor(cfg)
        block = [cfg.special(s) for s in self.family.lead] + [self.image_id] * cfg.n_image_tokens \
            + [cfg.special(s) for s in self.family.tail] + [cfg.special(SEP)]
        self.register_buffer("block", torch.tensor(block), persistent=False)
        self.register_buffer("mrope", None, persistent=False)   # (3, S) M-RoPE positions of the prefix (Qwen)
        self.rope_delta = 0                                      # and the offset of every position after it
        if self.family.mrope:
            side = cfg.vision_size // cfg.patch
            ids = self._ids_of(torch.zeros(1, cfg.instr_len, dtype=torch.long))
            pos, delta = self.lm.model.get_rope_index(ids, mm_token_type_ids=(ids == self.image_id).int(),
                                                      image_grid_thw=torch.tensor([[1, side, side]]))
            self.mrope, self.rope_delta = pos[:, 0], int(delta)

    # -- the prefix -----------------------------------------------------------------------------------------------
    @property
    def visual(self) -> slice:
        return self.cfg.perception

    def _ids_of(self, instruction: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        if instruction.ndim != 2 or instruction.shape[1] != c.instr_len:
            raise ValueError(f"instruction has shape {tuple(instruction.shape)}; valid: (batch, {c.instr_len})")
        if instruction.numel() and (instruction.min() < 0 or instruction.max() >= c.instr_vocab):
            raise ValueError(f"instruction ids must lie in [0, {c.instr_vocab}) (the ids above are reserved)")
        return torch.cat([instruction, self.block.to(instruction.device).expand(instruction.shape[0], -1)], 1)

    def pixel_inputs(self, prefix: dict) -> dict:
        """The camera frames through the family's own image processor -> its model's pixel arguments."""
        img, s = prefix.get("image"), self.cfg.image_size
        if img is None or img.dtype != torch.uint8 or img.ndim != 4 or tuple(img.shape[1:]) != (s, s, 3):
            got = "none" if img is None else f"{tuple(img.shape)} {img.dtype}"
            raise ValueError(f"prefix['image'] is {got}; valid: uint8 frames (batch, {s}, {s}, 3)")
        frames = list(img.cpu().numpy())
        out = self.processor(images=[[f] for f in frames] if self.family.nested else frames, return_tensors="pt")
        w = self.lm.get_input_embeddings().weight
        return {k: v.to(w.device, w.dtype) if v.is_floating_point() else v.to(w.device) for k, v in out.items()}

    def generate_inputs(self, prefix: dict) -> dict:
        """What a user of the family passes to `generate` for this prefix (its processor's outputs)."""
        ids = self._ids_of(prefix["instruction"])
        extra = {}
        if self.family.mrope:
            extra["mm_token_type_ids"] = (ids == self.image_id).int()
        if not self.family.causal_prefix:
            extra["token_type_ids"] = torch.zeros_like(ids)
        return {"input_ids": ids, "attention_mask": torch.ones_like(ids), **self.pixel_inputs(prefix), **extra}

    def embed_prefix(self, prefix: dict) -> torch.Tensor:
        ids = self._ids_of(prefix["instruction"])
        x = self.lm.get_input_embeddings()(ids)
        feats = self.lm.model.get_image_features(**self.pixel_inputs(prefix)).pooler_output
        feats = torch.cat(list(feats)) if isinstance(feats, (list, tuple)) else feats.reshape(-1, feats.shape[-1])
        slots = ids == self.image_id
        if feats.shape[0] != int(slots.sum()):
            raise ValueError(f"the vision tower gave {feats.shape[0]} image features for {int(slots.sum())} "
                             "placeholders; valid: frames the processor turns into one image each")
        return x.masked_scatter(slots[..., None], feats.to(x.dtype))

    def forward_train(self, *args, **kwargs):
        raise NotImplementedError("training a VLM policy is not part of the VLM adapter (issue 48: random weights "
                                  "only); valid: models/hf.py's HFTokenModel for a trainable HF policy")

    # -- positions and attention per family -----------------------------------------------------------------------
    def position_ids(self, positions: torch.Tensor, batch: int) -> torch.Tensor | None:
        """Logical positions (T,) -> the LM's position ids; None where the LM's own (from the cache length) apply."""
        if self.mrope is None:
            return None
        P = self.cfg.prefix_len
        table = self.mrope[:, positions.clamp(max=P - 1)]
        pos = torch.where(positions < P, table, positions + self.rope_delta)
        return pos[:, None].expand(3, batch, -1)

    def _lm(self, kv, **kw):
        x = kw["inputs_embeds"] if "inputs_embeds" in kw else kw["input_ids"]
        B, T = x.shape[:2]
        first = kv.get_seq_length()              # positions follow the cache length (layer 0: never pruned)
        if self.mrope is not None and "position_ids" not in kw:
            kw["position_ids"] = self.position_ids(torch.arange(first, first + T, device=x.device), B)
        if not self.family.causal_prefix and first == 0:      # 0: the bidirectional prefix, 1: causal after it
            kw["token_type_ids"] = (torch.arange(T, device=x.device) >= self.cfg.prefix_len).long().expand(B, -1)
        return super()._lm(kv, **kw)

    @torch.no_grad()
    def prefill_block(self, prefix: dict, tokens: torch.Tensor, block: int | None = None):
        """Prefix and action tokens (B, T) in one forward call -> (logits (B, T+1, vocab) at positions P-1..P+T-1,
        the cache of length P+T): prefill + forward(tokens, cache, P) fused (one_forward, speculative)."""
        self._mask_kw(0, 0, 0, block)            # refuses a block width: this model is causal
        x = self.embed_prefix(prefix)
        S, T = x.shape[1], tokens.shape[1]
        if S + T > self.max_positions:
            raise ValueError(f"positions up to {S + T} exceed the LM's {self.max_positions} positions")
        x = torch.cat([x, self.lm.get_input_embeddings()(self._ids(tokens))], 1)
        kv = self._new_kv()
        out = self._lm(kv, inputs_embeds=x, logits_to_keep=T + 1)
        return self._token_logits(out.logits), HFCache(kv, S)

    # -- token reuse (decoders/token_reuse.py) --------------------------------------------------------------------
    def _no_reuse(self) -> None:
        if not self.family.causal_prefix:
            raise ValueError(f"token reuse needs a causal prefix, and {self.cfg.family} attends bidirectionally over "
                             "its image and prompt (prefix-LM), so every prefix token's keys and values depend on "
                             "the frame; valid families: " + ", ".join(f for f, v in FAMILIES.items()
                                                                      if v.causal_prefix))

    @property
    def cameras(self) -> dict[str, slice]:
        self._no_reuse()
        return {"image": self.cfg.perception}

    @property
    def patch(self) -> int:
        return self.cfg.image_size // self.cfg.tokens_per_side

    @property
    def fixed_prefix(self) -> int:
        """Prefix positions that depend on the instruction alone: it and the reserved ids opening the image block."""
        return self.cfg.perception.start

    @torch.no_grad()
    def prefill_reuse(self, prefix: dict, reference: HFCache, rows: torch.Tensor) -> tuple[torch.Tensor, HFCache]:
        """A prefill that runs only the prefix positions `rows` (sorted, ending at the last one) through the LM and
        takes every other position's keys and values from `reference` (an earlier unpruned prefill of this layout;
        left unchanged). Rows that are a suffix run as the LM's own causal continuation of the reference's first
        positions; scattered rows run with a 4-D mask over the reference's keys and their own, at their positions.
        The vision tower runs on the whole frame either way (what it saves is LM work)."""
        self._no_reuse()
        P = self.cfg.prefix_len
        rows = torch.as_tensor(rows, dtype=torch.long, device=self.block.device)
        ordered = rows.ndim == 1 and len(rows) and not bool((rows.diff() <= 0).any())
        if not ordered or int(rows[0]) < 0 or int(rows[-1]) != P - 1:
            raise ValueError(f"rows must be sorted distinct prefix positions ending at the last one ({P - 1}); "
                             f"got {rows.tolist()}")
        if reference.prefix_len != P or reference.keep is not None or reference.length < P:
            raise ValueError(f"reference must be an unpruned prefill cache of this model's prefix (prefix_len {P})")
        x = self.embed_prefix(prefix)
        B, r0, R = x.shape[0], int(rows[0]), len(rows)
        if reference.batch != B:
            raise ValueError(f"reference holds {reference.batch} batch rows, the prefix {B}")
        if R == P - r0:
            kv = _copy_kv(reference.kv, r0) if r0 else self._new_kv()
            out = self._lm(kv, inputs_embeds=x[:, r0:], logits_to_keep=1)
        else:
            kv = _copy_kv(reference.kv, P)
            reused = torch.ones(P, dtype=torch.bool, device=rows.device)
            reused[rows] = False
            seen = torch.cat([(torch.arange(P, device=rows.device)[None] <= rows[:, None]) & reused[None],
                              rows[None, :] <= rows[:, None]], 1)           # (R, P + R): old keys, then new
            pos = self.position_ids(rows, B)
            out = self._lm(kv, inputs_embeds=x[:, rows], logits_to_keep=1, attention_mask=_additive(seen, x.dtype)
                           [None, None], position_ids=rows[None].expand(B, -1) if pos is None else pos)
            for i in range(_n_cache_layers(kv)):     # the new keys and values into their positions, length P again
                k, v = _layer_kv(kv, i)
                nk, nv = k[:, :, :P].clone(), v[:, :, :P].clone()
                nk[:, :, rows], nv[:, :, rows] = k[:, :, P:], v[:, :, P:]
                _set_layer_kv(kv, i, nk, nv)
        return self._token_logits(out.logits[:, -1]), HFCache(kv, P)

    @staticmethod
    def stack(states: list[HFCache]) -> HFCache:
        """One cache of the batch rows of `states` in order (same lengths, unpruned): select's inverse."""
        a = states[0]
        if any(s.length != a.length or s.prefix_len != a.prefix_len or s.keep is not None for s in states):
            raise ValueError("caches to stack must be unpruned and have the same length and prefix_len")
        from transformers import DynamicCache  # the optional [hf] extra: imported where an HF model is used
        layers = []
        for i in range(_n_cache_layers(a.kv)):
            keys, values = zip(*(_layer_kv(s.kv, i) for s in states), strict=True)
            layers.append((torch.cat(keys), torch.cat(values)))
        return HFCache(DynamicCache(ddp_cache_data=layers), a.prefix_len)


def _copy_kv(kv, length: int):
    from transformers import DynamicCache  # the optional [hf] extra: imported where an HF model is used
    return DynamicCache(ddp_cache_data=[tuple(t[:, :, :length].clone() for t in _layer_kv(kv, i))
                                        for i in range(_n_cache_layers(kv))])


# -- random models ----------------------------------------------------------------------------------------------
LLAMA2_VOCAB = 32000 - 1024 - SPECIALS - N_BINS      # extra_vocab that makes a Llama 2 vocabulary of 32000
SIZES = {
    "tiny": {},
    # TinyLlama-1.1B's LM shape and a ViT-B/14 at 224 px (256 patches: OpenVLA's image-token count for llava)
    "1b": dict(d_model=2048, n_layers=22, n_heads=32, n_kv_heads=4, ff_dim=5632, extra_vocab=LLAMA2_VOCAB,
               vision_d=768, vision_layers=12, vision_heads=12, vision_ff=3072, vision_size=224, patch=14,
               image_size=224),
    # OpenVLA-7B's shape: Llama 2 7B and a ViT-L/14 at 224 px, 256 image tokens (its fused DINOv2 + SigLIP towers
    # are one ViT-L here); GPU only (random_vlm_model says why)
    "openvla": dict(d_model=4096, n_layers=32, n_heads=32, ff_dim=11008, extra_vocab=LLAMA2_VOCAB, vision_d=1024,
                    vision_layers=24, vision_heads=16, vision_ff=4096, vision_size=224, patch=14, image_size=224),
}
GPU_ONLY = {"openvla": ("llava",)}


def random_vlm_model(family: str = "llava", size: str = "tiny", seed: int = 0, dtype=torch.float32,
                     attn: str = "sdpa", weight_std: float | None = None, device="cpu", **overrides) -> HFVLMModel:
    """A VLM token model with random weights built from a config (nothing downloaded), on `device` in `dtype`.
    `weight_std` re-draws every matrix with that std (less smooth: harder cases for exactness tests)."""
    if size not in SIZES:
        raise KeyError(f"unknown VLM size {size!r}; valid: {', '.join(SIZES)}")
    if size in GPU_ONLY:
        if family not in GPU_ONLY[size]:
            raise KeyError(f"size {size!r} is {', '.join(GPU_ONLY[size])}'s shape; valid families for it: "
                           f"{', '.join(GPU_ONLY[size])}")
        if torch.device(device).type == "cpu":
            raise ValueError(f"size {size!r} is GPU only: its 7.1 B parameters are 26 GiB in float32 (13 GiB in "
                             "bfloat16) and a prefill of 273 positions takes minutes on a few CPU cores; valid: "
                             "--device cuda, or sizes tiny, 1b on the CPU")
    cfg = VLMConfig(**{**SIZES[size], "family": family, "attn": attn, **overrides})
    with torch.device(device):                   # built where it runs: a 7 B model never passes through CPU memory
        model = HFVLMModel(cfg, seed=seed, dtype=dtype if torch.device(device).type != "cpu" else None)
    if weight_std is not None:
        redraw_weights(model, weight_std, seed + 2)
    return model.to(device, dtype).eval()
