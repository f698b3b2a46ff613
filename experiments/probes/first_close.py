"""Where a LIBERO-Long-like policy first closes its gripper (AR, whole chunks), for object binding and localisation.
Usage: python -m experiments.probes.first_close CHECKPOINT EPISODES_PER_TASK > out.json
For each evaluation episode: the first step (of the first 250) whose executed action closes the gripper with the hand
within 9 cm of the table while the expert's current skill is a pick; reports the loose object nearest the hand then,
the expert's pick target, and the horizontal hand-to-nearest-object distance (m). None: no such close."""
import json
import sys

import numpy as np
from suites.libero_long.scene import TABLE_TOP

from probe_setup import policy_and_tasks

FIXTURE_KINDS = ("bin", "plate", "cabinet", "box")
s, ck, n, pol, tasks = policy_and_tasks()
out = {}
for name, t, env, ex in tasks:
    rows = []
    for idx in range(n):
        obs, _ = env.reset(seed=s.seed(name, "eval", idx))
        ex.reset()
        pol.reset(t, idx)
        step, hit = 0, None
        while step < 250 and hit is None:
            for a in pol.act(obs):
                ex.act(obs)
                skill = ex.current_skill()
                if a[6] > 0 and ex.eef[2] < TABLE_TOP + 0.09 and skill is not None and skill[0] == "pick":
                    loose = [k for k in ex.index if ex.kind[k] not in FIXTURE_KINDS]
                    near = min(loose, key=lambda k: np.linalg.norm(ex.pos(k)[:2] - ex.eef[:2]))
                    hit = (near, skill[1], round(float(np.linalg.norm(ex.pos(near)[:2] - ex.eef[:2])), 3))
                    break
                obs, *_ = env.step(a)
                step += 1
        rows.append(hit)
    done = [r for r in rows if r is not None]
    out[name] = {"closes": len(done), "on_target": sum(r[0] == r[1] for r in done), "rows": rows}
    print(name, out[name], file=sys.stderr, flush=True)
print(json.dumps({"checkpoint": ck, "episodes_per_task": n, "tasks": out}, indent=1))
