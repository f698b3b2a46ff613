"""Random-weight models and random prefixes: what exactness tests and the micro-benchmark run on."""
from __future__ import annotations

import torch

from models.transformer import ModelConfig, TokenModel

SIZES = {  # name -> (d_model, n_layers, n_heads); "3m" is the default ~3 M parameter model
    "tiny": (64, 2, 2),
    "small": (128, 3, 4),
    "3m": (256, 4, 4),
}


def random_model(size: str = "3m", weight_std: float = 0.02, seed: int = 0, dtype=torch.float32,
                 **cfg_overrides) -> TokenModel:
    """A TokenModel with random weights. A larger `weight_std` gives a less smooth model whose Jacobi iterations
    take longer to converge (harder cases for exactness tests)."""
    if size not in SIZES:
        raise KeyError(f"unknown model size {size!r}; valid: {', '.join(SIZES)}")
    d, L, H = SIZES[size]
    base = dict(state_dim=39, proprio_dim=4, action_dim=7, chunk=4)
    cfg = ModelConfig(**{**base, "d_model": d, "n_layers": L, "n_heads": H, **cfg_overrides})
    torch.manual_seed(seed)
    model = TokenModel(cfg)
    with torch.no_grad():
        for p in model.parameters():
            if p.dim() > 1:
                p.normal_(0.0, weight_std)
    return model.to(dtype).eval()


def random_prefix(cfg: ModelConfig, batch: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    pre = {"instruction": torch.randint(0, cfg.instr_vocab, (batch, cfg.instr_len), generator=g)}
    if cfg.state_dim:
        pre["state"] = torch.randn(batch, cfg.state_dim, generator=g)
    if cfg.object_slots:
        kinds = torch.randint(0, cfg.object_kinds, (batch, cfg.object_slots, 1), generator=g).float()
        pre["objects"] = torch.cat([kinds, torch.randn(batch, cfg.object_slots, cfg.object_cols, generator=g)], -1)
    if cfg.image_size:
        pre["image"] = torch.randint(0, 256, (batch, cfg.image_size, cfg.image_size, 3), generator=g,
                                     dtype=torch.uint8)
    if cfg.wrist_size:
        pre["wrist_image"] = torch.randint(0, 256, (batch, cfg.wrist_size, cfg.wrist_size, 3), generator=g,
                                           dtype=torch.uint8)
    if cfg.proprio_dim:
        pre["proprio"] = torch.randn(batch, cfg.proprio_dim, generator=g)
    if cfg.prev_action:
        pre["prev_action"] = torch.rand(batch, cfg.action_dim, generator=g) * 2 - 1
    return pre
