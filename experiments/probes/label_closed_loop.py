"""Closed-loop diagnosis (LIBERO-Long-like): the policy acts (AR, whole chunks); the Markov expert labels every visited
state. Usage: python -m experiments.probes.label_closed_loop CHECKPOINT EPISODES_PER_TASK > out.json
Reports, per expert phase, the share of steps whose executed action is off the expert's by > BIG_ERROR (0.5) on some dimension,
and the phase at the first big error of each episode."""
import sys, json, collections, numpy as np, torch
torch.set_num_threads(1)
from suites.libero_long import make_suite
from models.checkpoint import load_checkpoint
from bench.execution.policy import TokenPolicy
from training.dagger import BIG_ERROR
s = make_suite(); ck = sys.argv[1]; n = int(sys.argv[2])
model, atok, itok, _ = load_checkpoint(ck, suite="libero_long", action_dim=7)
pol = TokenPolicy(model, atok, itok, "ar")
by_phase = collections.defaultdict(lambda: [0, 0]); first = collections.Counter(); dims = np.zeros(7); total = 0; succ = 0
for name in s.tasks:
    t = s.task(name); env, ex = t.make_env(use_image=False), t.make_expert()
    for idx in range(n):
        obs, _ = env.reset(seed=s.seed(name, "eval", idx)); ex.reset(); pol.reset(t, idx)
        step, seen_first, done = 0, False, False
        while step < t.max_steps and not done:
            for a in pol.act(obs):
                e = ex.act(obs); err = np.abs(a - e); big = err.max() > BIG_ERROR
                ph = ex.phase if ":" in ex.phase else ex.phase + ":"     # skill:step, e.g. reach:travel
                by_phase[ph][0] += int(big); by_phase[ph][1] += 1; dims += err > BIG_ERROR; total += 1
                if big and not seen_first:
                    first[ph] += 1; seen_first = True
                obs, _, term, trunc, info = env.step(a); step += 1
                if term or trunc:
                    done = True; break
        succ += int(info["success"])
    env.close()
out = {"checkpoint": ck, "episodes": n * len(s.tasks), "successes": succ, "steps": total,
       "big_error_share_by_dim": (dims / total).round(3).tolist(),
       "by_expert_phase": {k: {"steps": v[1], "big_error_share": round(v[0] / v[1], 3)} for k, v in sorted(by_phase.items())},
       "first_big_error_phase": dict(first.most_common())}
print(json.dumps(out, indent=1))
