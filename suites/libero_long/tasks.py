"""The ten LIBERO-Long-like tasks: two chained sub-tasks per instruction, goal = conjunction of predicates.

Regions are (x_lo, x_hi, y_lo, y_hi) on the table, origin at the table centre, robot base at x = -0.61 facing +x.
`plan` is the scripted expert's skill list (see expert.py); distractors are on the table but in no predicate.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from suites.libero_long.predicates import Closed, In, On, Open, Stacked
from suites.libero_long.scene import Item

MAX_STEPS = 520
NEAR = (-0.22, 0.02)          # x band of loose objects, within easy reach


@dataclass(frozen=True)
class TaskSpec:
    name: str
    instruction: str
    items: tuple[Item, ...]
    goal: tuple
    plan: tuple            # expert skills: ("pick", obj, ("in"|"on", target, (dx, dy))), ("pull"|"push", cabinet), ("slide", box)
    distractors: tuple[str, ...]
    max_steps: int = MAX_STEPS


def _obj(name, kind, x=NEAR, y=(-0.3, 0.3), yaw=(-0.25, 0.25), hand_room=False):
    return Item(name, kind, (x[0], x[1], y[0], y[1]), yaw=yaw, hand_room=hand_room)


BIN = Item("bin", "bin", (0.04, 0.12, 0.16, 0.26), yaw=(-0.15, 0.15))
PLATE = Item("plate", "plate", (0.0, 0.1, -0.28, -0.16), yaw=(0.0, 0.0))
# An open drawer reaches 0.24 m towards the robot and spans the cabinet's y +- 0.105; the Panda hand is ~0.2 m wide
# across the fingers, so objects to grasp stay >= 0.1 m beside that footprint (sampling only knows the closed one).
CABINET = Item("cabinet", "cabinet", (0.12, 0.16, -0.03, 0.03), yaw=(0.0, 0.0))
CABINET_OPEN = Item("cabinet", "cabinet", (0.12, 0.16, -0.03, 0.03), yaw=(0.0, 0.0), joint_init=(0.12, 0.14))
CABINET_AJAR = Item("cabinet", "cabinet", (0.12, 0.16, 0.1, 0.16), yaw=(0.0, 0.0), joint_init=(0.06, 0.12))
BESIDE_DRAWER = dict(x=(-0.22, -0.04), y=(0.24, 0.33))
OTHER_SIDE = dict(x=(-0.22, -0.04), y=(-0.33, -0.24))
LIDBOX = Item("box", "box", (0.04, 0.1, -0.26, -0.16), yaw=(0.0, 0.0))

TASKS = [
    TaskSpec("can_and_milk_in_bin", "put both the can and the milk in the bin",
             (BIN, _obj("can", "can", y=(-0.3, 0.05)), _obj("milk", "milk", y=(-0.3, 0.05)),
              _obj("bread", "bread", y=(-0.3, 0.05)), _obj("green_cube", "cube:green", y=(-0.3, 0.05))),
             (In("can", "bin"), In("milk", "bin")),
             (("pick", "can", ("in", "bin", (0.0, -0.04))), ("pick", "milk", ("in", "bin", (0.0, 0.04)))),
             ("bread", "green_cube")),
    TaskSpec("cube_and_lemon_on_plate", "put the red cube and the lemon on the plate",
             (PLATE, _obj("red_cube", "cube:red", y=(-0.05, 0.3)), _obj("lemon", "lemon", y=(-0.05, 0.3)),
              _obj("can", "can", y=(-0.05, 0.3)), _obj("blue_cube", "cube:blue", y=(-0.05, 0.3))),
             (On("red_cube", "plate"), On("lemon", "plate")),
             (("pick", "red_cube", ("on", "plate", (0.0, -0.035))), ("pick", "lemon", ("on", "plate", (0.0, 0.035)))),
             ("can", "blue_cube")),
    TaskSpec("stack_red_on_green_and_bread_in_bin",
             "stack the red cube on the green cube and put the bread in the bin",
             (BIN, _obj("red_cube", "cube:red", y=(-0.3, 0.08)), _obj("green_cube", "cube:green", y=(-0.3, 0.08)),
              _obj("bread", "bread", y=(-0.3, 0.08)), _obj("lemon", "lemon", y=(-0.3, 0.08)),
              _obj("blue_cube", "cube:blue", y=(-0.3, 0.08))),
             (Stacked("red_cube", "green_cube"), In("bread", "bin")),
             (("pick", "red_cube", ("on", "green_cube", (0.0, 0.0))), ("pick", "bread", ("in", "bin", (0.0, 0.0)))),
             ("lemon", "blue_cube")),
    TaskSpec("stack_three_cubes", "stack the blue cube on the green cube, then the red cube on the blue cube",
             (_obj("green_cube", "cube:green"), _obj("blue_cube", "cube:blue"), _obj("red_cube", "cube:red"),
              _obj("yellow_cube", "cube:yellow"), _obj("can", "can")),
             (Stacked("blue_cube", "green_cube"), Stacked("red_cube", "blue_cube")),
             (("pick", "blue_cube", ("on", "green_cube", (0.0, 0.0))), ("pick", "red_cube", ("on", "blue_cube", (0.0, 0.0)))),
             ("yellow_cube", "can")),
    TaskSpec("open_drawer_and_put_cube_in", "open the drawer and put the yellow cube in it",
             (CABINET, _obj("yellow_cube", "cube:yellow", **BESIDE_DRAWER), _obj("red_cube", "cube:red", **BESIDE_DRAWER),
              _obj("lemon", "lemon", **OTHER_SIDE)),
             (Open("cabinet"), In("yellow_cube", "cabinet")),
             (("pull", "cabinet"), ("pick", "yellow_cube", ("in", "cabinet", (0.0, 0.0)))),
             ("red_cube", "lemon")),
    TaskSpec("put_cube_in_drawer_and_close", "put the red cube in the drawer and close it",
             (CABINET_OPEN, _obj("red_cube", "cube:red", **BESIDE_DRAWER), _obj("green_cube", "cube:green", **OTHER_SIDE),
              _obj("can", "can", **BESIDE_DRAWER)),
             (In("red_cube", "cabinet"), Closed("cabinet")),
             (("pick", "red_cube", ("in", "cabinet", (0.0, 0.0))), ("push", "cabinet")),
             ("green_cube", "can")),
    TaskSpec("open_box_and_put_lemon_in", "slide the lid of the box open and put the lemon in the box",
             # loose objects stay at x < -0.09, clear of the band the lid slides through
             (LIDBOX, _obj("lemon", "lemon", x=(-0.22, -0.09), y=(-0.1, 0.3)),
              _obj("bread", "bread", x=(-0.22, -0.09), y=(-0.1, 0.3)),
              _obj("blue_cube", "cube:blue", x=(-0.22, -0.09), y=(-0.3, 0.3))),
             (Open("box"), In("lemon", "box")),
             (("slide", "box"), ("pick", "lemon", ("in", "box", (0.0, 0.0)))),
             ("bread", "blue_cube")),
    TaskSpec("close_drawer_and_put_can_on_plate", "close the drawer and put the can on the plate",
             (CABINET_AJAR, PLATE, _obj("can", "can", x=(-0.22, -0.04), y=(-0.3, -0.1)),
              _obj("milk", "milk", x=(-0.22, -0.04), y=(-0.3, -0.1)),
              _obj("yellow_cube", "cube:yellow", x=(-0.22, -0.04), y=(-0.3, -0.1))),
             (Closed("cabinet"), On("can", "plate")),
             (("push", "cabinet"), ("pick", "can", ("on", "plate", (0.0, 0.0)))),
             ("milk", "yellow_cube")),
    TaskSpec("bread_on_plate_and_milk_in_bin", "put the bread on the plate and the milk in the bin",
             # four loose objects between the bin and the plate: the two to pick keep room for the hand (scene._place)
             (BIN, PLATE, _obj("bread", "bread", y=(-0.1, 0.1), hand_room=True),
              _obj("milk", "milk", y=(-0.1, 0.1), hand_room=True),
              _obj("lemon", "lemon", y=(-0.1, 0.1)), _obj("red_cube", "cube:red", y=(-0.1, 0.1))),
             (On("bread", "plate"), In("milk", "bin")),
             (("pick", "bread", ("on", "plate", (0.0, 0.0))), ("pick", "milk", ("in", "bin", (0.0, 0.0)))),
             ("lemon", "red_cube")),
    TaskSpec("red_cube_on_plate_and_blue_on_red", "put the red cube on the plate and stack the blue cube on it",
             (PLATE, _obj("red_cube", "cube:red", y=(-0.05, 0.3)), _obj("blue_cube", "cube:blue", y=(-0.05, 0.3)),
              _obj("lemon", "lemon", y=(-0.05, 0.3)), _obj("green_cube", "cube:green", y=(-0.05, 0.3))),
             (On("red_cube", "plate"), Stacked("blue_cube", "red_cube")),
             (("pick", "red_cube", ("on", "plate", (0.0, 0.0))), ("pick", "blue_cube", ("on", "red_cube", (0.0, 0.0)))),
             ("lemon", "green_cube")),
]
TASKS_BY_NAME = {t.name: t for t in TASKS}
# Per-object observation rows (env.object_rows): one slot per item of the largest task, and a kind index per item
# kind (0 = empty slot), fixed for the suite so that one model reads every task.
KINDS = ("",) + tuple(sorted({it.kind for t in TASKS for it in t.items}))
MAX_ITEMS = max(len(t.items) for t in TASKS)
