"""Shared setup of the LIBERO-Long-like closed-loop probes (first_close.py, reach_agreement.py): the checkpoint and
episode count from the command line, an AR policy on one torch thread, and each task's env (no camera) and expert."""
import sys

import torch

from bench.execution.policy import TokenPolicy
from models.checkpoint import load_checkpoint
from suites.libero_long import make_suite


def policy_and_tasks():
    """(suite, checkpoint path, episodes per task, policy, generator of (name, task, env, expert)); envs are closed
    after their task."""
    torch.set_num_threads(1)
    s = make_suite()
    ck, n = sys.argv[1], int(sys.argv[2])
    model, atok, itok, _ = load_checkpoint(ck, suite="libero_long", action_dim=7)
    pol = TokenPolicy(model, atok, itok, "ar")

    def tasks():
        for name in s.tasks:
            t = s.task(name)
            env = t.make_env(use_image=False)
            try:
                yield name, t, env, t.make_expert()
            finally:
                env.close()
    return s, ck, n, pol, tasks()
