import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch  # noqa: E402

# One thread: deterministic counts, and no oversubscription on small CI machines.
torch.set_num_threads(1)
