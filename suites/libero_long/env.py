"""Gymnasium wrapper: seeding, the observation dict of suites/base.py, goal predicates, on-demand rendering.

Rendering on demand: the "image" entry of an observation is rendered only when somebody reads it. Observations are
`LazyImageObs` dicts; obs["image"] (or iterating / copying the dict) renders the agent-view frame of the state the
observation was taken in and caches it. Each observation keeps a copy of qpos (and the episode's fixture poses), so
reading it later -- after more steps, as a collector that stores observations and writes them at the end does --
still renders that observation's state (on a scratch MjData). `env.render_obs_image()` renders the current state
explicitly, and `make_env(render_every_step=True)` renders eagerly on every reset/step (for measuring).
The expert reads only "state" and "proprio", so expert rollouts never render.
"""
from __future__ import annotations

import atexit
import logging
import time
import weakref

import gymnasium as gym
import h5py
import mujoco
import numpy as np

from suites.base import DEFAULT_IMAGE_SIZE
from suites.libero_long import objects as O
from suites.libero_long.camera import AGENTVIEW, camera_basis
from suites.libero_long.predicates import evaluate
from suites.libero_long.scene import LongHorizonScene
from suites.libero_long.tasks import KINDS, MAX_ITEMS, TASKS

OBJECT_COLS = 13       # kind index, pos(3), quat wxyz(4), pos - eef(3), joint, has_joint

logging.getLogger("robosuite").setLevel(logging.ERROR)
for _h in logging.getLogger("robosuite").handlers:
    _h.setLevel(logging.ERROR)


# EGL contexts freed after mujoco.egl's own atexit teardown raise noisy errors, so close the live renderers first:
# the hook is registered after the first Renderer exists (atexit runs last-registered first).
_LIVE_RENDERERS: "weakref.WeakSet" = weakref.WeakSet()


def _close_renderers():
    for r in list(_LIVE_RENDERERS):
        try:
            r.close()
        except Exception:
            pass


def _aim_camera(m, cam, camera: dict):
    """Fix the model's camera `cam` where `camera` (pos, lookat, fovy) says, through camera.py's one basis."""
    eye, (right, up, fwd), _ = camera_basis(camera)
    rot = np.stack([right, up, -fwd], axis=1)          # camera looks along its -z, y up
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.flatten())
    m.cam_pos[cam], m.cam_quat[cam], m.cam_fovy[cam] = eye, quat, camera["fovy"]
    m.cam_mode[cam] = mujoco.mjtCamLight.mjCAMLIGHT_FIXED
    m.cam_bodyid[cam] = 0


class LazyImageObs(dict):
    """dict whose camera values ("image", and "wrist_image" with the wrist camera) are produced by callbacks on
    first access (see module docstring)."""

    def __init__(self, data, renders: dict):
        super().__init__(data)
        self._renders = renders        # key -> () -> that camera's image of the state this observation was taken in

    def __missing__(self, key):
        if key not in self._renders:
            raise KeyError(key)
        img = self._renders[key]()
        self[key] = img
        return img

    def _ensure(self):
        for key in self._renders:
            if not dict.__contains__(self, key):
                self[key]

    def __contains__(self, key):
        return key in self._renders or dict.__contains__(self, key)

    def __iter__(self):
        self._ensure()
        return dict.__iter__(self)

    def keys(self):
        self._ensure()
        return dict.keys(self)

    def items(self):
        self._ensure()
        return dict.items(self)

    def values(self):
        self._ensure()
        return dict.values(self)

    def __reduce__(self):
        # pickling / deepcopy yields a plain dict with the images rendered (the env itself is not picklable)
        self._ensure()
        return (dict, (dict(dict.items(self)),))

    def __len__(self):
        return dict.__len__(self) + sum(not dict.__contains__(self, k) for k in self._renders)


WRIST_CAMERA = "robot0_eye_in_hand"        # robosuite's Panda carries it: the grasp seen from the hand


class LiberoLongEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, spec, image_size: int = DEFAULT_IMAGE_SIZE, camera: str = "agentview",
                 render_every_step: bool = False, full_mesh: bool = False, use_image: bool = True, seed_fn=None,
                 wrist: bool = False):
        self.spec_ = spec
        self._seed_fn = seed_fn
        self.max_steps = spec.max_steps
        self.scene = LongHorizonScene(spec.items, horizon=spec.max_steps)
        self.items = spec.items
        self.goal = spec.goal
        self.render_every_step = render_every_step
        self.use_image = use_image
        self.wrist = wrist and use_image       # a second frame, "wrist_image", of the same size from the hand
        self.image_size = image_size
        self.render_mode = "rgb_array"
        self._m, self._d = self.scene.sim.model._model, self.scene.sim.data._data
        self._paint_collision_geoms()
        if camera == "agentview":
            _aim_camera(self._m, self._m.camera(camera).id, AGENTVIEW)
        self._renderer = None
        self._camera = camera
        self._vopt = mujoco.MjvOption()
        # group 0 = collision geometry (~8 ms/frame on this CPU); full_mesh adds robosuite's visual meshes (~90 ms)
        self._vopt.geomgroup[:] = 0
        self._vopt.geomgroup[0] = 1
        if full_mesh:
            self._vopt.geomgroup[1] = 1
        self._tick = 0
        self._render_ms: list[float] = []          # wall ms of each frame rendered (render_stats)
        self._scratch = mujoco.MjData(self._m)     # for rendering observations of past states
        self._fixture_poses = (np.zeros(0, dtype=int), np.zeros((0, 3)), np.zeros((0, 4)))
        self._t = 0
        self._rng = np.random.default_rng()
        self._kind_index = [KINDS.index(it.kind) for it in self.items]     # fixed per task: once, not per step
        n_state = 10 * len(self.items) + len(self.scene.art_qpos)
        spaces = {"state": gym.spaces.Box(-np.inf, np.inf, (n_state,), np.float32),
                  "objects": gym.spaces.Box(-np.inf, np.inf, (MAX_ITEMS, OBJECT_COLS), np.float32),
                  "proprio": gym.spaces.Box(-np.inf, np.inf, (9,), np.float32),
                  "eef_pos": gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)}
        if use_image:
            spaces["image"] = gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        if self.wrist:
            spaces["wrist_image"] = gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)

    def _paint_collision_geoms(self):
        """Give each item's collision geoms its own colour (robosuite paints them all dark red)."""
        m = self._m
        table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table_collision")
        if table >= 0:
            m.geom_rgba[table] = (0.78, 0.72, 0.62, 1)
        for it in self.items:
            color = O.COLORS[it.kind.split(":")[1]] if it.kind.startswith("cube:") else None
            for g in self.scene._subtree_geoms[it.name]:
                if m.geom_group[g] != 0:
                    continue
                if color is None:
                    vis = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, (m.geom(g).name or "") + "_vis")
                    c = m.geom_rgba[vis] if vis >= 0 else np.array(O.COLORS[O.XML_OBJECTS.get(it.kind, (0, "grey"))[1]])
                else:
                    c = color
                m.geom_rgba[g] = c
                m.geom_matid[g] = -1

    # ---- gym API ------------------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options=None):
        if options and "init_state" in options:
            if self._seed_fn is None:
                raise ValueError("this env was built without a suite; pass seed= instead of options['init_state']")
            seed = self._seed_fn(options.get("split", "eval"), int(options["init_state"]))
        super().reset(seed=seed)
        rng = np.random.default_rng(seed) if seed is not None else np.random.default_rng(self._rng.integers(2**63))
        self.scene.placement_rng = rng
        self._raw = self.scene.reset()
        self._t = 0
        self._tick += 1
        ids = np.array([self.scene.body_ids[it.name] for it in self.items if it.fixture], dtype=int)
        self._fixture_poses = (ids, self._m.body_pos[ids].copy(), self._m.body_quat[ids].copy())
        n, ok = evaluate(self.goal, self.scene)
        return self._obs(), {"success": ok, "subgoals": n}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._raw, _, _, _ = self.scene.step(action)
        self._t += 1
        self._tick += 1
        holds = {str(p): bool(p(self.scene)) for p in self.goal}
        ok = all(holds.values())
        info = {"success": ok, "subgoals": sum(holds.values()), "predicates": holds}
        return self._obs(), float(ok), ok, self._t >= self.max_steps, info

    def render(self):
        return self.render_obs_image()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.scene.close()

    # ---- observations -------------------------------------------------------------------------------------------
    def state_vector(self) -> np.ndarray:
        """[pos(3), quat wxyz(4)] per item in task order, each articulated fixture's joint, then each item's position
        relative to the end effector (see meta["state_layout"])."""
        d = self._d
        parts = [np.concatenate([d.xpos[self.scene.body_ids[it.name]], d.xquat[self.scene.body_ids[it.name]]])
                 for it in self.items]
        parts.append(np.array([self.scene.joint(n) for n in self.scene.art_qpos]))
        base = np.concatenate(parts).astype(np.float32)
        return with_object_to_eef(base, np.asarray(self._raw["robot0_eef_pos"], np.float32), len(self.items))

    def object_rows(self) -> np.ndarray:
        """(MAX_ITEMS, OBJECT_COLS): the numbers of `state_vector`, one row per item in task order (the rest zero):
        [kind index into tasks.KINDS, pos(3), quat wxyz(4), pos - eef(3), joint, has_joint]. For per-object
        perception tokens: a policy attends to one object's row instead of unpicking a mixed vector."""
        d, eef = self._d, np.asarray(self._raw["robot0_eef_pos"], np.float32)
        rows = np.zeros((MAX_ITEMS, OBJECT_COLS), np.float32)
        for i, it in enumerate(self.items):
            b = self.scene.body_ids[it.name]
            rows[i, 0] = self._kind_index[i]
            rows[i, 1:4], rows[i, 4:8] = d.xpos[b], d.xquat[b]
            rows[i, 8:11] = d.xpos[b] - eef
            if it.name in self.scene.art_qpos:
                rows[i, 11:13] = self.scene.joint(it.name), 1.0
        return rows

    def _obs(self):
        r = self._raw
        eef = np.asarray(r["robot0_eef_pos"], dtype=np.float32)
        data = {"state": self.state_vector(), "objects": self.object_rows(), "eef_pos": eef,
                "proprio": np.concatenate([eef, r["robot0_eef_quat"], r["robot0_gripper_qpos"]]).astype(np.float32)}
        cameras = {}
        if self.use_image:
            cameras = {"image": self._camera, **({"wrist_image": WRIST_CAMERA} if self.wrist else {})}
        if self.render_every_step:
            data.update({k: self.render_obs_image(camera=cam) for k, cam in cameras.items()})
            cameras = {}
        renders = {}
        if cameras:
            qpos, fixtures = self._d.qpos.copy(), self._fixture_poses
            renders = {k: (lambda cam=cam: self._render_snapshot(qpos, fixtures, cam)) for k, cam in cameras.items()}
        return LazyImageObs(data, renders)

    def _render_snapshot(self, qpos, fixtures, camera=None):
        # always via the scratch data, so an image read now and one read later are bit-identical (the live
        # data's xpos lag its qpos by one physics substep after mj_step)
        m, ids = self._m, fixtures[0]
        live = m.body_pos[ids].copy(), m.body_quat[ids].copy()
        m.body_pos[ids], m.body_quat[ids] = fixtures[1], fixtures[2]
        try:
            return self.render_obs_image(qpos, camera)
        finally:
            m.body_pos[ids], m.body_quat[ids] = live

    @property
    def render_settings(self) -> dict:
        """What a camera policy's frames are made of (recorded with its demonstrations, checkpoint and runs)."""
        return {"image_size": self.image_size, "camera": self._camera,
                "wrist_camera": WRIST_CAMERA if self.wrist else None,
                "geom_groups": [g for g in range(len(self._vopt.geomgroup)) if self._vopt.geomgroup[g]],
                "agentview": dict(AGENTVIEW) if self._camera == "agentview" else None,
                "renderer": f"mujoco {mujoco.__version__}"}

    def render_stats(self, reset: bool = False) -> dict:
        """Frames rendered (every camera) since the last reset of the counts and their median ms per frame."""
        ms = self._render_ms
        out = {"frames": len(ms), "render_ms": float(np.median(ms)) if ms else None}
        if reset:
            self._render_ms = []
        return out

    def render_obs_image(self, qpos=None, camera: str | None = None) -> np.ndarray:
        """Agent-view (or `camera`'s) RGB uint8 (H, W, 3) of the current simulator state (or of configuration
        `qpos`)."""
        t0 = time.perf_counter()
        try:
            return self._render(qpos, camera)
        finally:
            self._render_ms.append(1e3 * (time.perf_counter() - t0))

    def _render(self, qpos, camera):
        self._scratch.qpos[:] = self._d.qpos if qpos is None else qpos
        mujoco.mj_forward(self._m, self._scratch)
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self._m, self.image_size, self.image_size)
            if not _LIVE_RENDERERS:
                atexit.unregister(_close_renderers)
                atexit.register(_close_renderers)
            _LIVE_RENDERERS.add(self._renderer)
        self._renderer.update_scene(self._scratch, camera=camera or self._camera, scene_option=self._vopt)
        return self._renderer.render().copy()


def with_object_to_eef(base: np.ndarray, eef: np.ndarray, n_items: int) -> np.ndarray:
    """Append each item's position minus the end effector's (robosuite's `<obj>_to_robot0_eef_pos` features, what
    low-dimensional BC policies are usually given) to `base` = [pos, quat] per item + joints; works on (..., D)."""
    pos = base[..., :7 * n_items].reshape(*base.shape[:-1], n_items, 7)[..., :3]
    rel = (pos - eef[..., None, :]).reshape(*base.shape[:-1], 3 * n_items)
    return np.concatenate([base, rel.astype(base.dtype)], -1)


def upgrade_demo_file(path) -> int:
    """Bring a demo file collected before the eef-relative features existed up to the current state layout, in
    place (`python -m suites.libero_long.env upgrade FILE...`); returns how many demos were changed."""
    specs = {t.name: t for t in TASKS}
    changed = 0
    with h5py.File(path, "a") as f:
        for name, g in f["data"].items():
            task = g.attrs["task"]
            task = task.decode() if isinstance(task, bytes) else str(task)
            spec = specs[task]
            n, j = len(spec.items), sum(it.kind in ("cabinet", "box") for it in spec.items)
            st = g["obs/state"][()]
            if st.shape[1] == 10 * n + j:
                continue
            if st.shape[1] != 7 * n + j:
                raise ValueError(f"{path}:{name}: state has {st.shape[1]} columns, expected {7 * n + j} or {10 * n + j}")
            new = with_object_to_eef(st, g["obs/eef_pos"][()].astype(st.dtype), n)
            del g["obs/state"]
            g["obs"].create_dataset("state", data=new)
            changed += 1
    return changed


if __name__ == "__main__":
    import sys
    if len(sys.argv) < 3 or sys.argv[1] != "upgrade":
        raise SystemExit("usage: python -m suites.libero_long.env upgrade FILE.hdf5 [FILE...]")
    for p in sys.argv[2:]:
        print(p, upgrade_demo_file(p), "demos upgraded")
