"""LIBERO-Long-like suite on robosuite: ten two-stage tasks (see tasks.py), fixed 50 initial states per task.

    suite = make_suite(); task = suite.task("can_and_milk_in_bin")
    env = task.make_env()                       # optional: image_size=, render_every_step=, full_mesh=, camera=
    obs, info = env.reset(seed=suite.seed(task.name, "eval", i))   # i in 0..49 -> initial state i
    obs, info = env.reset(options={"init_state": i})                # the same, range-checked by Suite.seed
    obs["image"]                                # rendered now, on first access (see env.py); or env.render_obs_image()
"""
from __future__ import annotations

from functools import partial

from suites.base import Suite, Task
from suites.quiet import quiet_robosuite

quiet_robosuite()        # before anything in this package imports robosuite

SUITE_NAME = "libero_long"
N_INIT_STATES = 50


def _make_env(spec, suite, **kwargs):
    from suites.libero_long.env import LiberoLongEnv          # robosuite import is slow; only pay it when an env is built
    # reset(options={"init_state": i, "split": "eval"}) goes through Suite.seed, which range-checks i
    return LiberoLongEnv(spec, seed_fn=lambda split, i: suite.seed(spec.name, split, i), **kwargs)


def _make_expert(spec):
    from suites.libero_long.expert import ScriptedExpert  # robosuite: about 1 s, imported only when the LIBERO-Long-like suite is used
    return ScriptedExpert(spec)


def make_suite() -> Suite:
    from suites.libero_long.scene import CONTROL_HZ  # robosuite: about 1 s, imported only when the suite is used
    from suites.libero_long.tasks import TASKS  # robosuite: about 1 s, imported only when the LIBERO-Long-like suite is used
    tasks = {}
    for spec in TASKS:
        layout = [f"{it.name}.pos[3],quat_wxyz[4]" for it in spec.items]
        layout += [f"{it.name}.joint" for it in spec.items if it.kind in ("cabinet", "box")]
        layout += [f"{it.name}.pos_minus_eef[3]" for it in spec.items]
        tasks[spec.name] = Task(
            name=spec.name, instruction=spec.instruction, max_steps=spec.max_steps, n_subgoals=len(spec.goal),
            make_env=None, make_expert=partial(_make_expert, spec),
            meta={"predicates": [str(p) for p in spec.goal], "distractors": list(spec.distractors),
                  "objects": [it.name for it in spec.items], "state_layout": layout,
                  "image": "lazy: rendered on first obs['image'] access; env.render_obs_image() for the current state"})
    # action: OSC pose deltas (6; zero holds the pose) and the gripper (dim 6: -1 open, as at reset, +1 closed)
    suite = Suite(name=SUITE_NAME, action_dim=7, tasks=tasks, binary_action_dims=(6,), has_image=True,
                  n_init_states=N_INIT_STATES, control_hz=float(CONTROL_HZ), hold_dims=(6,), rest=(-1.0,))
    for spec in TASKS:
        tasks[spec.name].make_env = partial(_make_env, spec, suite)
    return suite
