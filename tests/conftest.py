import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# A command that hits a bug re-raises it (common.cli.command), so a failing test shows the traceback, not one line.
os.environ.setdefault("VLA_DEBUG", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from models.checkpoint import save_checkpoint  # noqa: E402
from models.tokenizers import ActionTokenizer, InstructionTokenizer  # noqa: E402
from models.transformer import ModelConfig, TokenModel  # noqa: E402

# One thread: deterministic counts, and no oversubscription on small CI machines.
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    """A tiny Meta-World checkpoint for runner tests: random weights are enough to exercise the runner; it is built,
    not downloaded or trained."""
    tok = ActionTokenizer(np.full(4, -1.0), np.full(4, 1.0))
    return save_checkpoint(tmp_path_factory.mktemp("ck") / "tiny", tiny_model().eval(), tok,
                           InstructionTokenizer(max_len=12))


def tiny_model() -> TokenModel:
    """The tiny config with seeded random weights (std 0.3, so that argmaxes are not all ties)."""
    torch.manual_seed(0)
    model = TokenModel(tiny_config())
    with torch.no_grad():
        for p in model.parameters():
            if p.dim() > 1:
                p.normal_(0, 0.3)
    return model


def tiny_config() -> ModelConfig:
    return ModelConfig(action_dim=4, chunk=4, d_model=32, n_layers=2, n_heads=2, instr_len=12, state_dim=39,
                       proprio_dim=4, suite="metaworld")
