import importlib.abc
import os
import sys

# The optional extras (pyproject.toml) by the package each installs; a test that needs one skips, naming it.
EXTRAS = {"transformers": "hf", "ray": "ray"}
# VLA_WITHOUT=transformers,ray: those packages cannot be imported here, as if their extras were not installed, so that
# the bare `.[test]` profile is tested in any environment (tests/test_install_profiles.py). Set before anything below
# imports; processes the tests spawn (pool workers) do not see it, and none of them needs an extra.
WITHOUT = {m.strip() for m in os.environ.get("VLA_WITHOUT", "").split(",") if m.strip()}


class _Without(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in WITHOUT:
            raise ModuleNotFoundError(f"No module named {name!r} (VLA_WITHOUT={','.join(sorted(WITHOUT))})",
                                      name=name)
        return None


if WITHOUT:
    for loaded in [m for m in sys.modules if m.partition(".")[0] in WITHOUT]:
        del sys.modules[loaded]
    sys.meta_path.insert(0, _Without())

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


def importorskip_extra(module: str):
    """pytest.importorskip, the skip's reason naming the extra that installs `module` (and how to install it)."""
    extra = EXTRAS[module]
    return pytest.importorskip(module, reason=f"needs {module}, the [{extra}] extra: pip install -e '.[{extra}]'")


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    """A tiny Meta-World checkpoint for runner tests: random weights are enough to exercise the runner; it is built,
    not downloaded or trained."""
    tok = ActionTokenizer(np.full(4, -1.0), np.full(4, 1.0))
    return save_checkpoint(tmp_path_factory.mktemp("ck") / "tiny", tiny_model().eval(), tok,
                           InstructionTokenizer(max_len=12))


# training.train at a size that trains in a second: the training tests' common options
TINY_TRAIN = ["--d-model", "32", "--layers", "1", "--heads", "2", "--batch", "8", "--steps", "6", "--eval-every", "3",
              "--threads", "1"]


@pytest.fixture(scope="session")
def train_demo_files(tmp_path_factory):
    """Two Meta-World demonstrations each of reach and push, in two files (collections run in parallel on disjoint
    task sets), as a comma-separated --data value."""
    from suites.collect import collect  # the simulator: only for the tests that train
    d = tmp_path_factory.mktemp("demos")
    collect("metaworld", ["reach"], 2, d / "a.hdf5", progress=False)
    collect("metaworld", ["push"], 2, d / "b.hdf5", progress=False)
    return f"{d / 'a.hdf5'},{d / 'b.hdf5'}"


@pytest.fixture(scope="session")
def tiny_chunk_ckpt(tmp_path_factory):
    """The tiny checkpoint as a chunk-attention (discrete-diffusion) model, for the diffusion decoders' runs."""
    tok = ActionTokenizer(np.full(4, -1.0), np.full(4, 1.0))
    return save_checkpoint(tmp_path_factory.mktemp("ck") / "tiny_chunk", tiny_model(attention="chunk").eval(), tok,
                           InstructionTokenizer(max_len=12))


def tiny_model(**changes) -> TokenModel:
    """The tiny config with seeded random weights (std 0.3, so that argmaxes are not all ties); `changes` to its
    config (attention="chunk": the discrete-diffusion kind)."""
    torch.manual_seed(0)
    model = TokenModel(ModelConfig(**{**tiny_config().to_dict(), **changes}))
    with torch.no_grad():
        for p in model.parameters():
            if p.dim() > 1:
                p.normal_(0, 0.3)
    return model


def tiny_config() -> ModelConfig:
    return ModelConfig(action_dim=4, chunk=4, d_model=32, n_layers=2, n_heads=2, instr_len=12, state_dim=39,
                       proprio_dim=4, suite="metaworld")
