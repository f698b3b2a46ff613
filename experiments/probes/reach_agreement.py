"""Teacher-forced reach agreement (LIBERO-Long-like): the expert drives, the policy (AR) is asked at every step of the
expert's first reach (until its first grasp); reports per task the share of steps whose horizontal action is off
the expert's by more than training.dagger.BIG_ERROR (0.5) on x or y, and the share pointing away (cosine < 0, both
longer than 0.2): object selection and localisation on the expert's own states, without compounding errors.
Usage: python -m experiments.probes.reach_agreement CHECKPOINT EPISODES_PER_TASK > out.json"""
import json
import sys

import numpy as np
from training.dagger import BIG_ERROR

from probe_setup import policy_and_tasks

s, ck, n, pol, tasks = policy_and_tasks()
out = {}
for name, t, env, ex in tasks:
    away = total = first_away = off = steps = 0
    for idx in range(n):
        obs, _ = env.reset(seed=s.seed(name, "eval", idx))
        ex.reset()
        for step in range(200):
            e = ex.act(obs)
            if ex.phase == "grasp" or ex.current_skill() is None or ex.current_skill()[0] != "pick":
                break
            pol.reset(t, idx)                       # a fresh chunk from this state
            a = pol.act(obs)[0]
            pe, pa = e[:2], a[:2]
            steps += 1
            off += bool(np.abs(pa - pe).max() > BIG_ERROR)
            if np.linalg.norm(pe) > 0.2 and np.linalg.norm(pa) > 0.2:
                bad = float(pe @ pa) < 0
                away += bad
                total += 1
                if step == 0:
                    first_away += bad
            obs, *_ = env.step(e)
    out[name] = {"reach_steps": steps, "off_share": round(off / max(steps, 1), 3),
                 "away_share": round(away / max(total, 1), 3), "away_at_step0": first_away}
    print(name, out[name], file=sys.stderr, flush=True)
print(json.dumps({"checkpoint": ck, "episodes_per_task": n, "tasks": out}, indent=1))
