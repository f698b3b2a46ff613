"""Meta-World MT10 (v3) as a Suite: ten single-arm tasks with a 4-D action (dx, dy, dz, gripper) and a 39-D state.

Task variations. Meta-World's benchmark classes (MT1/MT10) pre-sample only 50 fixed goal/object layouts per task
(`_make_tasks`, global np.random) and freeze one via `set_task`. We want "seed -> variation" for any seed, with
demo and eval seeds never sharing a layout, so we bypass the benchmark classes: the env samples a fresh
`rand_vec` from its own `_random_reset_space` with `self.np_random` (`seeded_rand_vec=True`, unfrozen), and
`reset(seed=s)` re-seeds `np_random` first. The per-env rejection loops in `reset_model` (e.g. goal too close to the
object) draw from the same generator, so the whole initial state is a pure function of the seed.
"""
from __future__ import annotations

import functools
import warnings
from typing import Any

import gymnasium as gym
import numpy as np

from suites.base import Suite, Task

MAX_STEPS = 500   # Meta-World's own max_path_length; its env raises if stepped past it
# One env step = frame_skip 5 x MuJoCo timestep 2.5 ms = 12.5 ms of simulated time (the Sawyer envs' own values;
# tests/bench/test_latency.py checks them against the env's dt)
CONTROL_HZ = 80.0
GRIPPER_DIM, GRIPPER_OPEN = 3, -1.0     # action (dx, dy, dz, gripper effort): -1 opens, as at reset

# name (env id without "-v3") -> instruction. Wording describes what the success check measures.
INSTRUCTIONS = {
    "reach": "move the gripper to the goal position",
    "push": "push the puck to the goal",
    "pick-place": "pick up the puck and place it at the goal",
    "door-open": "open the door",
    "drawer-open": "open the drawer",
    "drawer-close": "close the drawer",
    "button-press-topdown": "press the button down from the top",
    "peg-insert-side": "insert the peg into the hole from the side",
    "window-open": "slide the window open",
    "window-close": "slide the window closed",
}


def _env_id(task: str) -> str:
    return f"{task}-v3"


class MetaWorldEnv(gym.Env):
    """Goal-observable Meta-World env with dict observations and seed-determined task variation.

    Built once; `reset(seed=s)` only re-seeds and resets (~ms), so one env serves a whole evaluation run.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: str, max_steps: int = MAX_STEPS):
        if task not in INSTRUCTIONS:
            raise KeyError(f"unknown Meta-World task {task!r}; valid: {', '.join(INSTRUCTIONS)}")
        from metaworld.env_dict import ENV_CLS_MAP   # heavy import, only where an env is really built

        env = ENV_CLS_MAP[_env_id(task)]()
        # Same steps as metaworld's goal-observable wrapper classes, minus their reset from the *global* np.random:
        # the goal must be visible, and the cached obs space must be rebuilt, because step() clips the observation
        # to it (with the hidden-goal space the goal would be clipped to zeros).
        env._partially_observable = False
        env.__dict__.pop("sawyer_observation_space", None)
        env._set_task_called = True        # MT10 tasks have no extra task kwargs, so set_task would only do this
        env._freeze_rand_vec = False       # sample a new variation on every reset ...
        env.seeded_rand_vec = True         # ... from env.np_random, which reset(seed=) controls
        env.max_path_length = max_steps
        self._env = env
        self.task = task
        self.max_steps = max_steps
        self._t = 0
        self._subgoals = 0

        f32 = np.float32
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=f32)
        self.observation_space = gym.spaces.Dict({
            "state": gym.spaces.Box(-np.inf, np.inf, (39,), dtype=f32),
            "proprio": gym.spaces.Box(-np.inf, np.inf, (4,), dtype=f32),
            "eef_pos": gym.spaces.Box(-np.inf, np.inf, (3,), dtype=f32),
        })

    @staticmethod
    def _obs(state: np.ndarray) -> dict[str, np.ndarray]:
        s = np.asarray(state, dtype=np.float32)
        # state layout: hand xyz (0:3), gripper opening (3), objects (4:18), previous frame (18:36), goal (36:39)
        return {"state": s, "proprio": s[:4].copy(), "eef_pos": s[:3].copy()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.seed(int(seed))   # metaworld's reset() ignores its seed argument; seed() sets np_random
        state, _ = self._env.reset()
        self._t = 0
        self._subgoals = 0
        return self._obs(state), {"success": False, "subgoals": 0,
                                  "rand_vec": np.array(self._env._last_rand_vec, dtype=np.float64)}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float32).reshape(4), -1.0, 1.0)
        state, reward, terminated, truncated, mw_info = self._env.step(a)
        self._t += 1
        success = bool(mw_info.get("success", False))   # Meta-World's *current* success, not latched
        self._subgoals = max(self._subgoals, int(success))   # sub-goals reached so far: latched
        info: dict[str, Any] = {k: float(v) for k, v in mw_info.items() if k != "success"}
        info.update(success=success, subgoals=self._subgoals)
        truncated = bool(truncated) or self._t >= self.max_steps
        return self._obs(state), float(reward), bool(terminated), truncated, info

    def close(self):
        self._env.close()


class MetaWorldExpert:
    """Meta-World's shipped scripted policy (stateless, reads the 39-D state incl. the goal)."""

    def __init__(self, task: str):
        from metaworld.policies import ENV_POLICY_MAP  # metaworld: about 1 s of gymnasium/mujoco set-up, imported only when its expert is used

        if task not in INSTRUCTIONS:
            raise KeyError(f"unknown Meta-World task {task!r}; valid: {', '.join(INSTRUCTIONS)}")
        self.policy = ENV_POLICY_MAP[_env_id(task)]()
        # policy.move() warns whenever a P-gain response exceeds 1 (i.e. constantly); the env clips anyway.
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")

    def reset(self) -> None:
        pass

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        a = self.policy.get_action(np.asarray(obs["state"], dtype=np.float64))
        return np.clip(a, -1.0, 1.0).astype(np.float32)


def make_env(task: str) -> MetaWorldEnv:
    return MetaWorldEnv(task)


def make_expert(task: str) -> MetaWorldExpert:
    return MetaWorldExpert(task)


def make_suite() -> Suite:
    # functools.partial of module-level functions: picklable, so worker processes can build their own envs.
    tasks = {
        name: Task(name=name, instruction=instr, max_steps=MAX_STEPS, n_subgoals=1,
                   make_env=functools.partial(make_env, name), make_expert=functools.partial(make_expert, name),
                   meta={"env_id": _env_id(name), "benchmark": "MT10"})
        for name, instr in INSTRUCTIONS.items()
    }
    return Suite(name="metaworld", action_dim=4, tasks=tasks, binary_action_dims=(), has_image=False,
                 aliases={_env_id(t): t for t in tasks},       # Meta-World's own names (push-v3) too
                 control_hz=CONTROL_HZ, hold_dims=(GRIPPER_DIM,), rest=(GRIPPER_OPEN,))
