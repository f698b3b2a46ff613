"""Scripted expert: waypoint planner on privileged state ("state" + "proprio"), one generator per skill.

Skills: pick (approach above, descend, close, lift, carry, lower, release, retreat), pull / push a drawer by hooking
its handle bar with the closed gripper, slide a box lid by pushing its knob. Position control is proportional on the
end-effector error (the OSC goal is clipped to 0.05 m/step and lags, so a P-gain ~10/m saturates only far away);
orientation is held pointing down, with the yaw turned to the object's for grasps.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from . import objects as O
from .scene import TABLE_TOP

KP, KR = 12.0, 2.0
Z_CARRY = TABLE_TOP + 0.25
DOWN = Rotation.from_euler("x", np.pi)
GRIP_OPEN, GRIP_CLOSE = -1.0, 1.0
# where to hold each kind, above its AABB centre (tall milk cartons are held a little high)
GRASP_DZ = {"milk": 0.02}
# grasp yaws equivalent for the object (fingers close along the hand's y axis); the lemon is only graspable across
YAW_SYMMETRY = {"cube": np.pi / 2, "milk": np.pi / 2, "can": np.pi / 2, "lemon": np.pi, "bread": np.pi / 2}
HAND_HALF = (0.045, 0.12)     # Panda hand footprint (x, y in the hand frame), from 0.026 m above the grip site up
FINGER_HALF = (0.02, 0.06)    # open fingers' footprint, reaching 0.02 m below the grip site
FIXTURE_RADIUS = {"bin": 0.09, "cabinet": 0.1, "box": 0.075}


def _base_kind(kind: str) -> str:
    return "cube" if kind.startswith("cube:") else kind


def _wrap(a: float, period: float) -> float:
    return (a + period / 2) % period - period / 2


class ScriptedExpert:
    def __init__(self, spec):
        self.spec = spec
        self.index = {it.name: i for i, it in enumerate(spec.items)}
        self.kind = {it.name: it.kind for it in spec.items}
        arts = [it.name for it in spec.items if it.kind in ("cabinet", "box")]
        self.art_index = {n: 7 * len(spec.items) + i for i, n in enumerate(arts)}
        self.reset()

    # ---- Expert protocol ----------------------------------------------------------------------------------------
    def reset(self):
        self._gen = self._run()
        self.yaw = 0.0
        self.obs = None

    def act(self, obs) -> np.ndarray:
        self.obs = obs
        try:
            return next(self._gen)
        except StopIteration:
            return self._action(self.eef, GRIP_OPEN)

    # ---- state access -------------------------------------------------------------------------------------------
    @property
    def eef(self):
        return np.asarray(self.obs["proprio"][:3], dtype=np.float64)

    def pos(self, name):
        i = 7 * self.index[name]
        return np.asarray(self.obs["state"][i:i + 3], dtype=np.float64)

    def obj_yaw(self, name):
        i = 7 * self.index[name] + 3
        w, x, y, z = self.obs["state"][i:i + 4]
        return float(Rotation.from_quat([x, y, z, w]).as_euler("xyz")[2])

    def joint(self, name):
        return float(self.obs["state"][self.art_index[name]])

    def extent(self, name):
        k = _base_kind(self.kind[name])
        if k == "plate":
            return -O.PLATE_HALF_H, O.PLATE_HALF_H
        lo, hi, _ = O.KIND_EXTENT[k]
        return lo, hi

    # ---- control primitives -------------------------------------------------------------------------------------
    def _action(self, target, grip):
        a = np.zeros(7)
        a[:3] = np.clip(KP * (np.asarray(target) - self.eef), -1, 1)
        q = self.obs["proprio"][3:7]                  # xyzw
        err = (Rotation.from_euler("z", self.yaw) * DOWN * Rotation.from_quat(q).inv()).as_rotvec()
        a[3:6] = np.clip(KR * err, -1, 1)
        a[6] = grip
        return a

    def rot_error(self):
        q = self.obs["proprio"][3:7]
        return float(np.linalg.norm((Rotation.from_euler("z", self.yaw) * DOWN * Rotation.from_quat(q).inv()).as_rotvec()))

    def move(self, target_fn, grip, tol=0.01, max_steps=80, until=None, rot_tol=None):
        for _ in range(max_steps):
            t = np.asarray(target_fn())
            reached = np.linalg.norm(t - self.eef) < tol and (rot_tol is None or self.rot_error() < rot_tol)
            if reached or (until is not None and until()):
                return
            yield self._action(t, grip)

    def wait(self, grip, n, target=None):
        t = self.eef.copy() if target is None else np.asarray(target)
        for _ in range(n):
            yield self._action(t, grip)

    def up(self, grip, z=Z_CARRY):
        start = self.eef.copy()
        yield from self.move(lambda: np.array([start[0], start[1], z]), grip, tol=0.02)

    # ---- skills -------------------------------------------------------------------------------------------------
    def _run(self):
        yield from self.wait(GRIP_OPEN, 1)
        for skill in self.spec.plan:
            yield from getattr(self, "skill_" + skill[0])(*skill[1:])
        while True:
            yield self._action(self.eef, GRIP_OPEN)

    def grasp_offset(self, name):
        lo, hi = self.extent(name)
        return (lo + hi) / 2 + GRASP_DZ.get(_base_kind(self.kind[name]), 0.0)

    def skill_pick(self, obj, dest):
        if self.eef[2] < Z_CARRY - 0.05:
            yield from self.up(GRIP_OPEN)
        gz = self.grasp_offset(obj)
        self.yaw = self.grasp_yaw(obj, gz)
        # turn the hand at carry height (clear of tall neighbours), then descend straight down
        yield from self.move(lambda: np.r_[self.pos(obj)[:2], Z_CARRY - 0.04], GRIP_OPEN, tol=0.015, rot_tol=0.08)
        yield from self.move(lambda: self.pos(obj) + [0, 0, gz], GRIP_OPEN, tol=0.006, max_steps=50)
        yield from self.wait(GRIP_CLOSE, 10)
        yield from self.up(GRIP_CLOSE)
        release = self.release_point(obj, dest, gz)
        yield from self.move(lambda: np.array([*release()[:2], Z_CARRY]), GRIP_CLOSE, tol=0.015, max_steps=100)
        yield from self.move(release, GRIP_CLOSE, tol=0.008, max_steps=50)
        yield from self.wait(GRIP_OPEN, 8, target=release())
        self.yaw = 0.0
        yield from self.up(GRIP_OPEN)

    def grasp_yaw(self, obj, gz):
        """Among the object's symmetric grasp yaws, the one whose hand footprint keeps the most clearance from
        neighbours tall enough to reach the hand (the hand is ~0.2 m wide across the fingers)."""
        base = _wrap(self.obj_yaw(obj), YAW_SYMMETRY[_base_kind(self.kind[obj])])
        cands = [base + k * np.pi / 2 for k in (-1, 0, 1)]
        cands = [c for c in cands if abs(c) <= np.pi / 2 + 1e-6
                 and abs(_wrap(c - base, YAW_SYMMETRY[_base_kind(self.kind[obj])])) < 1e-6]
        p = self.pos(obj)
        grip_z = p[2] + gz

        def clearance(yaw):
            c, s = np.cos(yaw), np.sin(yaw)
            worst = np.inf
            for other, kind in self.kind.items():
                if other == obj or kind == "plate":
                    continue
                q = self.pos(other)
                if kind in FIXTURE_RADIUS:
                    r, top = FIXTURE_RADIUS[kind], np.inf
                else:
                    lo, hi, r = O.KIND_EXTENT[_base_kind(kind)]
                    top = q[2] + hi
                d = q[:2] - p[:2]
                local = np.abs([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
                for half, bottom in ((HAND_HALF, grip_z + 0.026), (FINGER_HALF, grip_z - 0.02)):
                    if top > bottom:
                        worst = min(worst, max(local[0] - half[0], local[1] - half[1]) - r)
            return worst

        scores = [(min(clearance(c), 0.03), -abs(c), c) for c in cands]   # beyond 3 cm prefer the smallest turn
        return max(scores)[2]

    def release_point(self, obj, dest, gz):
        mode, target, (dx, dy) = dest
        lo_obj, _ = self.extent(obj)
        if mode == "on":
            _, hi = self.extent(target)
            return lambda: self.pos(target) + [dx, dy, hi + (gz - lo_obj) + 0.012]
        kind = self.kind[target]
        if kind == "bin":
            rim, centre = O.BIN_SIZE[2] / 2, lambda: self.pos(target)
        elif kind == "box":
            rim, centre = O.LIDBOX["outer"][2], lambda: self.pos(target)
        elif kind == "cabinet":
            rim, centre = None, lambda: self.drawer_drop_point(target)
        else:
            raise ValueError(f"cannot put things in {target!r} ({kind})")
        if rim is None:
            return lambda: centre() + [dx, dy, gz - lo_obj + 0.02]
        return lambda: centre() + [dx, dy, rim + gz - lo_obj + 0.02]

    # ---- drawer -------------------------------------------------------------------------------------------------
    def drawer_frame(self, cab):
        """World position of the drawer body (cabinet yaw is 0 in every task)."""
        cx, cy, cz = O.DRAWER["cab"]
        bx, by, bz = O.DRAWER["box"]
        w = O.DRAWER["wall"]
        return self.pos(cab) + np.array([-(cx - bx) + w - self.joint(cab), 0, -cz + w + 0.004 + bz])

    def handle(self, cab):
        bx = O.DRAWER["box"][0]
        return self.drawer_frame(cab) + np.array([-bx - O.DRAWER["handle_gap"] - 0.006, 0, 0])

    def drawer_drop_point(self, cab):
        """Middle of the part of the drawer that sticks out of the cabinet, at the drawer's rim height."""
        d = self.drawer_frame(cab)
        inner_back = d[0] - O.DRAWER["box"][0] + 0.006
        front = self.pos(cab)[0] - O.DRAWER["cab"][0]
        return np.array([(inner_back + front) / 2, d[1], d[2] + O.DRAWER["box"][2]])

    def skill_pull(self, cab):
        if self.eef[2] < Z_CARRY - 0.05:
            yield from self.up(GRIP_CLOSE)
        gap = O.DRAWER["handle_gap"]
        hook = lambda: self.handle(cab) + [0.006 + gap / 2, 0, 0]
        yield from self.move(lambda: hook() + [0, 0, 0.12], GRIP_CLOSE, tol=0.015)
        yield from self.move(hook, GRIP_CLOSE, tol=0.008, max_steps=50)
        goal = O.DRAWER["travel"] - 0.005
        start = hook()
        yield from self.move(lambda: start - [O.DRAWER["travel"] + 0.02, 0, 0], GRIP_CLOSE, tol=0.005, max_steps=80,
                             until=lambda: self.joint(cab) >= goal)
        yield from self.up(GRIP_OPEN)

    def skill_push(self, cab):
        if self.eef[2] < Z_CARRY - 0.05:
            yield from self.up(GRIP_CLOSE)
        front = lambda: self.handle(cab) - [0.006 + 0.035, 0, 0]
        yield from self.move(lambda: front() + [0, 0, 0.12], GRIP_CLOSE, tol=0.015)
        yield from self.move(front, GRIP_CLOSE, tol=0.008, max_steps=50)
        closed_face = self.handle(cab)[0] + self.joint(cab) - 0.006
        y, z = self.eef[1], self.handle(cab)[2]
        yield from self.move(lambda: np.array([closed_face - 0.005, y, z]), GRIP_CLOSE, tol=0.004, max_steps=80,
                             until=lambda: self.joint(cab) <= 0.003)
        back = self.eef - [0.05, 0, 0]
        yield from self.move(lambda: back, GRIP_CLOSE, tol=0.02, max_steps=20)
        yield from self.up(GRIP_OPEN)

    # ---- sliding lid --------------------------------------------------------------------------------------------
    def knob(self, box):
        ox, oy, oz = O.LIDBOX["outer"]
        k, lt = O.LIDBOX["knob"], 0.005
        lid = self.pos(box) + np.array([0, self.joint(box), oz + 0.001 + lt + k])
        return lid + np.array([0, -oy + 0.03, -k + lt + O.KNOB_HALF_H])

    def skill_slide(self, box):
        if self.eef[2] < Z_CARRY - 0.05:
            yield from self.up(GRIP_CLOSE)
        behind = lambda: self.knob(box) + [0, -0.012 - 0.03, 0.004]
        yield from self.move(lambda: behind() + [0, 0, 0.10], GRIP_CLOSE, tol=0.015)
        yield from self.move(behind, GRIP_CLOSE, tol=0.008, max_steps=50)
        start = behind()
        goal = O.LIDBOX["travel"] - 0.015
        yield from self.move(lambda: start + [0, O.LIDBOX["travel"] + 0.01, 0], GRIP_CLOSE, tol=0.005, max_steps=80,
                             until=lambda: self.joint(box) >= goal)
        yield from self.up(GRIP_OPEN)
