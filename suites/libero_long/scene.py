"""The robosuite environment behind every task: Panda + OSC_POSE on a table with the task's items.

Everything the task needs to know about the scene goes through `Item` specs; placement is drawn from each item's
declared region with an explicit numpy Generator (robosuite's own samplers use the global np.random), so the same
seed always yields the same initial state.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import robosuite
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.models.arenas import TableArena
from robosuite.models.tasks import ManipulationTask

from suites.libero_long import objects as O

TABLE_SIZE = (0.9, 1.2, 0.05)
TABLE_TOP = 0.8
# The Panda hand seen from above at the expert's grasp yaw (fingers closing along world y): half extents in x and y
# from 0.026 m above the grip site up. Items with `hand_room` get no neighbour taller than TALL inside it.
HAND_HALF_XY, TALL, ROOM_MARGIN = (0.045, 0.12), 0.06, 0.01


@dataclass(frozen=True)
class Item:
    name: str
    kind: str                                   # "cube:<colour>", an XML_OBJECTS key, or a FIXTURES key
    region: tuple[float, float, float, float]   # x_lo, x_hi, y_lo, y_hi on the table (table centre = origin)
    yaw: tuple[float, float] = (-0.25, 0.25)
    joint_init: tuple[float, float] = (0.0, 0.0)   # articulated fixtures: initial joint range
    hand_room: bool = False                     # keep the grasping hand's footprint clear of tall neighbours (_place)

    @property
    def fixture(self) -> bool:
        return self.kind in O.FIXTURES


def build_object(item: Item):
    if item.kind.startswith("cube:"):
        return O.cube(item.name, item.kind.split(":")[1])
    if item.kind in O.XML_OBJECTS:
        return O.xml_object(item.name, item.kind)
    return O.FIXTURES[item.kind](item.name)


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])   # wxyz


CONTROL_HZ = 20         # robosuite's control_freq: env steps per simulated second (LIBERO's own 20 Hz)


class LongHorizonScene(ManipulationEnv):
    def __init__(self, items: list[Item], horizon: int = 520):
        self.items = list(items)
        self.table_offset = np.array((0, 0, TABLE_TOP))
        self.placement_rng: np.random.Generator | None = None
        super().__init__(
            robots="Panda", controller_configs=robosuite.controllers.load_composite_controller_config(controller="BASIC"),
            base_types="default", gripper_types="default", initialization_noise=None, use_camera_obs=False,
            has_renderer=False, has_offscreen_renderer=False, control_freq=CONTROL_HZ, lite_physics=True,
            horizon=horizon, ignore_done=True, hard_reset=False, renderer="mujoco")

    # ---- model -------------------------------------------------------------------------------------------------
    def _load_model(self):
        super()._load_model()
        self.robots[0].robot_model.set_base_xpos(self.robots[0].robot_model.base_xpos_offset["table"](TABLE_SIZE[0]))
        arena = TableArena(table_full_size=TABLE_SIZE, table_friction=(1.0, 5e-3, 1e-4), table_offset=self.table_offset)
        arena.set_origin([0, 0, 0])
        self.mj_objects = {it.name: build_object(it) for it in self.items}
        self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[r.robot_model for r in self.robots],
                                      mujoco_objects=list(self.mj_objects.values()))

    def _setup_references(self):
        super()._setup_references()
        m = self.sim.model._model
        self.body_ids = {n: m.body(o.root_body).id for n, o in self.mj_objects.items()}
        self.free_qpos = {}      # movable item -> qpos address of its free joint
        self.art_qpos = {}       # articulated fixture -> qpos address of its slide joint
        self.child_ids = {}      # articulated fixture -> body id of the moving part (drawer / lid)
        for it in self.items:
            obj = self.mj_objects[it.name]
            if it.fixture:
                for j in obj.joints:
                    self.art_qpos[it.name] = m.jnt_qposadr[m.joint(j).id]
                    self.child_ids[it.name] = m.jnt_bodyid[m.joint(j).id]
            else:
                self.free_qpos[it.name] = m.jnt_qposadr[m.joint(obj.joints[0]).id]
        self._subtree_geoms = {n: [g for g in range(m.ngeom) if self._in_subtree(m, m.geom_bodyid[g], b)
                                   and m.geom_contype[g] + m.geom_conaffinity[g] > 0]
                               for n, b in self.body_ids.items()}
        gripper = self.robots[0].gripper["right"]
        self.finger_geoms = {m.geom(g).id for g in gripper.contact_geoms}
        self.eef_site = self.robots[0].eef_site_id["right"]
        self._extents = {}

    @staticmethod
    def _in_subtree(m, body, root):
        while body > 0:
            if body == root:
                return True
            body = m.body_parentid[body]
        return False

    def reward(self, action=None):
        return 0.0

    # ---- placement ----------------------------------------------------------------------------------------------
    def _reset_internal(self):
        super()._reset_internal()
        if self.placement_rng is not None:
            self._place(self.placement_rng)

    def _place(self, rng: np.random.Generator):
        """Draw every item's place from its region (greedy, in item order, rejecting overlaps and tall items in a
        hand_room item's hand footprint); a draw that paints itself into a corner starts over from the first item
        with the same generator, so a seed still gives one layout."""
        for _ in range(50):
            layout = self._draw_layout(rng)
            if layout is not None:
                break
        else:
            raise RuntimeError(f"could not place the items {[it.name for it in self.items]} in their regions")
        m, d = self.sim.model._model, self.sim.data._data
        for it, xy, yaw, joint in layout:
            lo, _ = self.extent(it.name)
            pos = np.array([xy[0], xy[1], TABLE_TOP - lo[2] + 0.001])
            if it.fixture:
                m.body_pos[self.body_ids[it.name]] = pos
                m.body_quat[self.body_ids[it.name]] = _yaw_quat(yaw)
                if joint is not None:
                    d.qpos[self.art_qpos[it.name]] = joint
            else:
                a = self.free_qpos[it.name]
                d.qpos[a:a + 7] = np.concatenate([pos, _yaw_quat(yaw)])
        mujoco.mj_forward(m, d)

    def _draw_layout(self, rng: np.random.Generator):
        placed: list[tuple[np.ndarray, float, bool, bool]] = []    # xy, radius, tall, hand_room
        layout = []

        def in_hand(centre, other, r):     # `other` (radius r) inside the hand footprint over `centre`
            return bool(np.all(np.abs(other - centre) < np.array(HAND_HALF_XY) + r + ROOM_MARGIN))

        for it in self.items:
            lo, hi = self.extent(it.name)
            radius = float(np.linalg.norm(np.maximum(-lo[:2], hi[:2])))
            tall = bool(hi[2] - lo[2] > TALL)
            for _ in range(500):
                xy = np.array([rng.uniform(it.region[0], it.region[1]), rng.uniform(it.region[2], it.region[3])])
                if all(np.linalg.norm(xy - p) > radius + r + 0.01
                       and not (it.hand_room and t and in_hand(xy, p, r))
                       and not (room and tall and in_hand(p, xy, radius)) for p, r, t, room in placed):
                    break
            else:
                return None
            yaw = rng.uniform(*it.yaw)      # drawn in this order (xy, yaw, joint) so that layouts stay as they were
            joint = rng.uniform(*it.joint_init) if it.fixture and it.name in self.art_qpos else None
            placed.append((xy, radius, tall, it.hand_room))
            layout.append((it, xy, yaw, joint))
        return layout

    # ---- SceneView (predicates) ---------------------------------------------------------------------------------
    def body_pos(self, name):
        return self.sim.data._data.xpos[self.body_ids[name]].copy()

    def body_rot(self, name):
        return self.sim.data._data.xmat[self.body_ids[name]].reshape(3, 3).copy()

    def extent(self, name):
        """Local AABB (lo, hi) of an item's collision geometry in its root-body frame, computed once at the
        model's rest configuration (articulated parts closed)."""
        if name not in self._extents:
            m = self.sim.model._model
            d = mujoco.MjData(m)
            mujoco.mj_forward(m, d)
            b = self.body_ids[name]
            R0, p0 = d.xmat[b].reshape(3, 3), d.xpos[b]
            pts = []
            for g in self._subtree_geoms[name]:
                c, h = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
                corners = c + h * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
                world = d.geom_xpos[g] + corners @ d.geom_xmat[g].reshape(3, 3).T
                pts.append((world - p0) @ R0)
            pts = np.concatenate(pts)
            self._extents[name] = (pts.min(0), pts.max(0))
        return self._extents[name]

    def joint(self, name):
        return float(self.sim.data._data.qpos[self.art_qpos[name]])

    def interior(self, name):
        """Cavity as (centre in world, rotation, half sizes in the cavity frame)."""
        kind = next(it.kind for it in self.items if it.name == name)
        d = self.sim.data._data
        if kind == "bin":
            half = np.array(O.BIN_SIZE) / 2
            body, wall = self.body_ids[name], 0.01
        elif kind == "cabinet":
            half = np.array(O.DRAWER["box"])
            body, wall = self.child_ids[name], 0.006
        elif kind == "box":
            half = np.array(O.LIDBOX["outer"])
            body, wall = self.body_ids[name], O.LIDBOX["wall"]
        else:
            raise KeyError(f"{name!r} ({kind}) has no interior")
        R = d.xmat[body].reshape(3, 3)
        centre = d.xpos[body] + R @ np.array([0, 0, wall / 2])
        inner = np.array([half[0] - wall, half[1] - wall, half[2] - wall / 2])
        return centre, R, inner

    def touching_gripper(self, name):
        d = self.sim.data._data
        geoms = self._subtree_geoms[name]
        for i in range(d.ncon):
            c = d.contact[i]
            if (c.geom1 in self.finger_geoms and c.geom2 in geoms) or (c.geom2 in self.finger_geoms and c.geom1 in geoms):
                return True
        return False
