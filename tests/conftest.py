import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# A command that hits a bug re-raises it (suites.cli.command), so a failing test shows the traceback, not one line.
os.environ.setdefault("VLA_DEBUG", "1")

import torch  # noqa: E402

# One thread: deterministic counts, and no oversubscription on small CI machines.
torch.set_num_threads(1)
