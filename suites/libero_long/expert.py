"""Scripted expert: a waypoint planner on privileged state ("state" + "proprio") that is Markov in its observation.

Every action is a function of the current observation alone: which skill of the task's plan is under way is read from
the scene (a pick is done once its object rests at its destination, a drawer skill once the joint is where it should
be), and so is the phase within a skill (the gripper's finger gap and the object's place relative to the hand tell
approach, grasp, carry and release apart). There are no counters and no plan decided once and remembered, so a policy
that sees the same observation can, in principle, reproduce the expert exactly — the property Meta-World's scripted
policies have and that the first, generator-based version of this expert lacked (its grasp yaw was chosen once from
clearance to neighbours and its gripper waited a fixed number of steps: behaviour cloning learnt neither, see
results/libero_long/probes/README.md). A Markov expert also re-grasps when an object slips, without special cases.

Skills: pick (approach above, descend, close, lift, carry, lower, release), pull / push a drawer by hooking its handle
bar with the closed gripper, slide a box lid by pushing its knob. Position control is proportional on the
end-effector error (the OSC goal is clipped to 0.05 m/step and lags, so a P-gain ~10/m saturates only far away);
orientation is held pointing down, at one fixed yaw for every grasp (grasp_yaw() says why; the object's own yaw varies
by at most 0.25 rad).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from suites.libero_long import objects as O
from suites.libero_long.scene import TABLE_TOP

KP, KR = 12.0, 2.0
Z_CARRY = TABLE_TOP + 0.25
Z_APPROACH = Z_CARRY - 0.04     # travel height above an object to grasp
DOWN = Rotation.from_euler("x", np.pi)
GRIP_OPEN, GRIP_CLOSE = -1.0, 1.0
GAP_OPEN = 0.074                # finger gap (m) above which the gripper counts as open (fully open: 0.080)
# where to hold each kind, above its AABB centre (tall milk cartons are held high: the palm meets the carton top 0.035 m above the grip site)
GRASP_DZ = {"milk": 0.04}
GRASP_YAW = 0.0               # hand yaw for every grasp (fingers close along world y); see grasp_yaw()
FUNNEL_SLOPE, FUNNEL_ROT, FUNNEL_FADE = 3.0, 0.3, 0.03   # reach funnel (see funnel()): m per m, m per rad, m
# finger gap when closed on each kind (measured: robot0_gripper_qpos[0] - [1] while carrying)
GRIP_WIDTH = {"cube": 0.0406, "can": 0.0497, "milk": 0.0396, "lemon": 0.0353, "bread": 0.0452}


def _base_kind(kind: str) -> str:
    return "cube" if kind.startswith("cube:") else kind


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
        """Nothing to forget (the expert keeps no state between steps); kept for the Expert protocol."""
        self.yaw = 0.0
        self.obs = None
        self.phase = None

    def act(self, obs) -> np.ndarray:
        self.obs = obs
        skill = self.current_skill()
        if skill is None:
            self.phase = "done"
            self.yaw = self.hand_yaw()
            return self._action(self.eef, GRIP_OPEN)
        return getattr(self, "act_" + skill[0])(*skill[1:])

    def current_skill(self):
        """The first skill of the plan not yet done, judged on the scene. Opening a container counts as done once
        the pick that needed it has its object inside, so a drawer closed afterwards does not send the expert back."""
        plan = self.spec.plan
        for i, skill in enumerate(plan):
            nxt = plan[i + 1] if i + 1 < len(plan) else None
            if skill[0] == "pick":
                done = self.placed(skill[1], skill[2])
            elif skill[0] == "pull":
                done = self.joint(skill[1]) >= O.DRAWER["travel"] - 0.01
            elif skill[0] == "push":
                done = self.joint(skill[1]) <= 0.006
            elif skill[0] == "slide":
                done = self.joint(skill[1]) >= O.LIDBOX["travel"] - 0.02
            else:
                raise ValueError(f"unknown skill {skill[0]!r}")
            if not done and skill[0] in ("pull", "slide") and nxt is not None and nxt[0] == "pick":
                done = nxt[2][1] == skill[1] and self.placed(nxt[1], nxt[2])
            if not done:
                return skill
        return None

    # ---- state access -------------------------------------------------------------------------------------------
    @property
    def eef(self):
        return np.asarray(self.obs["proprio"][:3], dtype=np.float64)

    @property
    def gap(self):
        p = self.obs["proprio"]
        return float(p[7] - p[8])

    def pos(self, name):
        i = 7 * self.index[name]
        return np.asarray(self.obs["state"][i:i + 3], dtype=np.float64)

    def quat(self, name):
        i = 7 * self.index[name] + 3
        w, x, y, z = self.obs["state"][i:i + 4]
        return Rotation.from_quat([x, y, z, w])

    def hand_yaw(self):
        q = self.obs["proprio"][3:7]                  # xyzw
        return float((Rotation.from_quat(q) * DOWN.inv()).as_euler("xyz")[2])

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

    def approach(self, target, grip, z_travel, yaw, xy_tol=0.015, rot_tol=None, phase="approach"):
        """Reach `target` from above: straight up to `z_travel` when low and not over it, across at that height,
        then down once over it (and turned to `yaw` within `rot_tol`). The hand keeps its yaw while rising."""
        target = np.asarray(target, dtype=np.float64)
        d = np.linalg.norm(target[:2] - self.eef[:2])
        low = self.eef[2] < z_travel - 0.03
        self.yaw = yaw
        if low and d < 2 * xy_tol or (not low and d < xy_tol and (rot_tol is None or self.rot_error() < rot_tol)):
            self.phase = phase + ":descend"
            return self._action(target, grip)
        if low:
            self.phase = phase + ":rise"
            self.yaw = self.hand_yaw()
            return self._action([self.eef[0], self.eef[1], z_travel], grip)
        self.phase = phase + ":travel"
        return self._action([target[0], target[1], z_travel], grip)

    def funnel(self, target, grip, z_travel, yaw, xy_tol=0.015, rot_tol=0.08, phase="reach"):
        """Reach `target` from above inside a funnel: the hand may go no lower than the target's height plus
        FUNNEL_SLOPE times its horizontal distance beyond `xy_tol` (plus a margin while its yaw is off by more than
        `rot_tol`), capped at `z_travel`; it moves across and down at once inside the funnel. Below the funnel it
        rises, its sideways motion faded out over FUNNEL_FADE below the funnel wall so it does not sweep the
        neighbours. Unlike approach()'s travel / descend / rise switch, the action is a continuous function of the
        hand's position, so a cloned policy slightly off the expert's path gets labels that agree with its
        neighbours' (the switch is where the cloned policies went back and forth, README)."""
        target = np.asarray(target, dtype=np.float64)
        self.yaw = yaw
        d = float(np.linalg.norm(target[:2] - self.eef[:2]))
        floor = min(z_travel, target[2] + FUNNEL_SLOPE * max(0.0, d - xy_tol)
                    + FUNNEL_ROT * max(0.0, self.rot_error() - rot_tol))
        w = float(np.clip((self.eef[2] - floor + FUNNEL_FADE) / FUNNEL_FADE, 0.0, 1.0))
        goal = np.array([*(self.eef[:2] + w * (target[:2] - self.eef[:2])), floor])
        self.phase = phase + (":rise" if w < 1 else ":travel" if floor >= z_travel else ":descend")
        return self._action(goal, grip)

    # ---- pick and place -----------------------------------------------------------------------------------------
    def grasp_offset(self, name):
        lo, hi = self.extent(name)
        return (lo + hi) / 2 + GRASP_DZ.get(_base_kind(self.kind[name]), 0.0)

    def grasp_yaw(self, obj):
        """The hand grasps at the same yaw (GRASP_YAW) whatever the object's: objects are placed within +-0.25 rad
        of it (tasks.py), which the parallel fingers square up on closing. Turning to the object's yaw (the smallest
        turn among its symmetric grasp yaws, or the one keeping clear of neighbours) made the turn's direction a
        discrete choice the cloned policy followed badly; a constant makes the rotation labels a function of the
        hand's own yaw only (that was not what held back the pick-and-place tasks, README). The hand needs room at
        this yaw: see scene.Item.hand_room. `obj` is kept for the protocol (a task may need per-object yaws)."""
        return GRASP_YAW

    def width(self, obj):
        return GRIP_WIDTH[_base_kind(self.kind[obj])]

    def near_hand(self, obj, xy=0.02, z=0.03):
        d = self.pos(obj) + [0, 0, self.grasp_offset(obj)] - self.eef
        return np.linalg.norm(d[:2]) < xy and abs(d[2]) < z

    def held(self, obj):
        """Closed on `obj`: the object sits between the fingers and the gap has stopped at its width."""
        return self.near_hand(obj) and self.width(obj) - 0.012 < self.gap < self.width(obj) + 0.004

    def placed(self, obj, dest):
        """`obj` at its destination and let go (the scene-side predicates, read from the observation)."""
        if self.near_hand(obj, 0.03, 0.04) and self.gap < self.width(obj) + 0.008:
            return False
        mode, target, _ = dest
        p = self.pos(obj)
        if mode == "on":
            lo_o, _ = self.extent(obj)
            _, hi_s = self.extent(target)
            reach = O.PLATE_RADIUS if self.kind[target] == "plate" else O.KIND_EXTENT[_base_kind(self.kind[target])][2]
            gap = (p[2] + lo_o) - (self.pos(target)[2] + hi_s)
            return bool(np.all(np.abs(p[:2] - self.pos(target)[:2]) < reach)) and abs(gap) <= 0.015
        kind = self.kind[target]
        if kind == "bin":
            centre, half, R = self.pos(target), np.array(O.BIN_SIZE) / 2 - [0.01, 0.01, 0.005], self.quat(target)
        elif kind == "box":
            centre, half, R = self.pos(target), np.array(O.LIDBOX["outer"]) - [O.LIDBOX["wall"]] * 3, self.quat(target)
        elif kind == "cabinet":
            centre, half, R = self.drawer_frame(target), np.array(O.DRAWER["box"]) - 0.006, Rotation.identity()
        else:
            raise ValueError(f"cannot put things in {target!r} ({kind})")
        d = R.inv().apply(p - centre)
        return bool(np.all(np.abs(d[:2]) < half[:2])) and -half[2] - 0.01 <= d[2] <= half[2] + 0.02

    def act_pick(self, obj, dest):
        gz = self.grasp_offset(obj)
        r = self.release_point(obj, dest, gz)()
        target_obj = r - [0, 0, gz]
        p = self.pos(obj)
        # at the release point (object there, hand over it): open and hold still until the object is let go
        if (np.linalg.norm(p[:2] - target_obj[:2]) < 0.015 and target_obj[2] - 0.05 < p[2] < target_obj[2] + 0.006
                and np.linalg.norm(self.eef[:2] - r[:2]) < 0.03):
            self.phase, self.yaw = "release", self.hand_yaw()
            return self._action(r, GRIP_OPEN)
        if self.held(obj):
            return self.approach(r, GRIP_CLOSE, Z_CARRY, self.hand_yaw(), phase="carry")
        g = p + [0, 0, gz]
        at_grasp = np.linalg.norm(self.eef - g) < 0.008
        closing = (self.near_hand(obj, 0.015, 0.02) and self.width(obj) - 0.012 < self.gap < GAP_OPEN)
        if at_grasp or closing:
            self.phase, self.yaw = "grasp", self.hand_yaw()
            return self._action(g, GRIP_CLOSE)
        return self.funnel(g, GRIP_OPEN, Z_APPROACH, self.grasp_yaw(obj), phase="reach")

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

    def act_pull(self, cab):
        bar = self.handle(cab)
        e = self.eef
        # hooked: the closed fingers are between the handle bar and the drawer front
        if (bar[0] + 0.004 < e[0] < bar[0] + 0.006 + O.DRAWER["handle_gap"] and abs(e[1] - bar[1]) < 0.03
                and abs(e[2] - bar[2]) < 0.015):
            self.phase, self.yaw = "pull", 0.0
            return self._action(bar + [-0.1, 0, 0], GRIP_CLOSE)
        hook = bar + [0.006 + O.DRAWER["handle_gap"] / 2, 0, 0]
        return self.approach(hook, GRIP_CLOSE, hook[2] + 0.12, 0.0, phase="hook")

    def act_push(self, cab):
        bar = self.handle(cab)
        e = self.eef
        closed_face = bar[0] + self.joint(cab) - 0.006     # where the hand is once the drawer is shut
        # in front of the handle bar, at its height: push towards the closed position
        if bar[0] - 0.06 < e[0] < bar[0] - 0.002 and abs(e[1] - bar[1]) < 0.04 and abs(e[2] - bar[2]) < 0.015:
            self.phase, self.yaw = "push", 0.0
            return self._action([closed_face - 0.005, bar[1], bar[2]], GRIP_CLOSE)
        front = bar - [0.006 + 0.035, 0, 0]
        return self.approach(front, GRIP_CLOSE, front[2] + 0.12, 0.0, phase="front")

    def knob(self, box):
        ox, oy, oz = O.LIDBOX["outer"]
        k, lt = O.LIDBOX["knob"], 0.005
        lid = self.pos(box) + np.array([0, self.joint(box), oz + 0.001 + lt + k])
        return lid + np.array([0, -oy + 0.03, -k + lt + O.KNOB_HALF_H])

    def act_slide(self, box):
        k = self.knob(box)
        e = self.eef
        behind = k + [0, -0.012 - 0.03, 0.004]
        # behind the knob (robot's -y side), at its height: push the lid along +y
        if k[1] - 0.06 < e[1] < k[1] - 0.012 and abs(e[0] - k[0]) < 0.02 and abs(e[2] - behind[2]) < 0.015:
            self.phase, self.yaw = "slide", 0.0
            return self._action([k[0], k[1] + 0.1, behind[2]], GRIP_CLOSE)
        return self.approach(behind, GRIP_CLOSE, behind[2] + 0.10, 0.0, phase="knob")
