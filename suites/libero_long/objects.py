"""Scene objects for the LIBERO-Long-like suite, built from robosuite primitives, composites and XML objects.

Movable objects get a free joint (placed through qpos). Fixtures (bin, plate, drawer cabinet, sliding-lid box) have no
root joint: they are welded to the world and placed by editing model.body_pos at reset, so the robot cannot shove them
around; the drawer and the lid keep their own slide joint.
"""
from __future__ import annotations

import numpy as np
from robosuite.models.objects import (BoxObject, BreadObject, CanObject, CompositeBodyObject, CompositeObject,
                                      CylinderObject, LemonObject, MilkObject)
from robosuite.utils.mjcf_utils import add_to_dict

# Colours double as the render colour of the collision geometry (group 0): robosuite paints every collision geom
# the same dark red, so env.py repaints them per object or the camera policy could not tell objects apart.
COLORS = {
    "red": (0.85, 0.1, 0.1, 1), "green": (0.1, 0.7, 0.15, 1), "blue": (0.15, 0.25, 0.9, 1),
    "yellow": (0.95, 0.85, 0.1, 1), "purple": (0.6, 0.2, 0.7, 1), "orange": (1.0, 0.5, 0.05, 1),
    "wood": (0.55, 0.35, 0.18, 1), "white": (0.9, 0.9, 0.88, 1), "grey": (0.5, 0.5, 0.52, 1),
    "dark": (0.25, 0.2, 0.15, 1),
}
CUBE_HALF = 0.022
XML_OBJECTS = {"can": (CanObject, "red"), "milk": (MilkObject, "white"), "bread": (BreadObject, "orange"),
               "lemon": (LemonObject, "yellow")}

# Fixture dimensions (metres, half sizes unless noted); predicates and experts read these too.
BIN_SIZE = (0.18, 0.18, 0.07)          # full outer size
PLATE_RADIUS, PLATE_HALF_H = 0.075, 0.006
DRAWER = dict(cab=(0.10, 0.12, 0.055), wall=0.008, box=(0.085, 0.105, 0.035), travel=0.14, handle_gap=0.09)
LIDBOX = dict(outer=(0.075, 0.075, 0.04), wall=0.008, travel=0.16, knob=0.016)
KNOB_HALF_H = 0.012   # the knob stands on the lid plate; k above is the lid body's half height budget
# Local AABB (z_lo, z_hi, horizontal half width) of each movable kind; the expert plans grasps from these and a
# test checks them against the compiled model.
KIND_EXTENT = {"cube": (-CUBE_HALF, CUBE_HALF, CUBE_HALF), "can": (-0.0404, 0.0398, 0.026),
               "milk": (-0.0610, 0.0830, 0.020), "lemon": (-0.0216, 0.0218, 0.020), "bread": (-0.0233, 0.0247, 0.020)}


def cube(name: str, color: str) -> BoxObject:
    return BoxObject(name=name, size=[CUBE_HALF] * 3, rgba=COLORS[color], density=300, friction=(1.5, 0.01, 0.001))


def xml_object(name: str, kind: str):
    cls, _ = XML_OBJECTS[kind]
    return cls(name=name)


def _walled_box(name, half, wall, color, density, joints, floor=True):
    """Open-top box of outer half-size `half`, centred on its own origin (a CompositeObject)."""
    hx, hy, hz = half
    args = {}
    if floor:
        add_to_dict(args, geom_types="box", geom_locations=(0, 0, -hz + wall / 2), geom_quats=(1, 0, 0, 0),
                    geom_sizes=(hx, hy, wall / 2), geom_names="floor", geom_rgbas=COLORS[color], geom_frictions=(1, 0.005, 0.0001))
    for i, (loc, size) in enumerate([((hx - wall / 2, 0, 0), (wall / 2, hy, hz)), ((-hx + wall / 2, 0, 0), (wall / 2, hy, hz)),
                                     ((0, hy - wall / 2, 0), (hx, wall / 2, hz)), ((0, -hy + wall / 2, 0), (hx, wall / 2, hz))]):
        add_to_dict(args, geom_types="box", geom_locations=loc, geom_quats=(1, 0, 0, 0), geom_sizes=size,
                    geom_names=f"wall{i}", geom_rgbas=COLORS[color], geom_frictions=(1, 0.005, 0.0001))
    args.update(name=name, total_size=half, locations_relative_to_center=True, obj_types="all", density=density,
                joints=joints)
    return CompositeObject(**args)


def bin_fixture(name="bin"):
    half = np.array(BIN_SIZE) / 2
    return _walled_box(name, half, 0.01, "wood", 1000, joints=None)


def plate_fixture(name="plate"):
    return CylinderObject(name=name, size=[PLATE_RADIUS, PLATE_HALF_H], rgba=COLORS["white"], joints=None,
                          friction=(1.5, 0.01, 0.001))


def drawer_fixture(name="cabinet"):
    """Cabinet opening towards the robot (-x) with one drawer on a slide joint; qpos = how far it is pulled out.

    The handle is a bar along y standing `handle_gap` off the drawer front, so a gripper can drop into the gap and
    hook it (pull to open) or push the front (close) without needing a grasp.
    """
    cx, cy, cz = DRAWER["cab"]
    w = DRAWER["wall"]
    shell = {}
    for gname, loc, size in [("bottom", (0, 0, -cz + w / 2), (cx, cy, w / 2)), ("top", (0, 0, cz - w / 2), (cx, cy, w / 2)),
                             ("back", (cx - w / 2, 0, 0), (w / 2, cy, cz)), ("left", (0, cy - w / 2, 0), (cx, w / 2, cz)),
                             ("right", (0, -cy + w / 2, 0), (cx, w / 2, cz))]:
        add_to_dict(shell, geom_types="box", geom_locations=loc, geom_quats=(1, 0, 0, 0), geom_sizes=size,
                    geom_names=gname, geom_rgbas=COLORS["wood"], geom_frictions=(1, 0.005, 0.0001))
    shell.update(name="shell", total_size=(cx, cy, cz), locations_relative_to_center=True, obj_types="all",
                 density=1000, joints=None)
    shell = CompositeObject(**shell)
    bx, by, bz = DRAWER["box"]
    box = {}
    dw = 0.006
    parts = [("floor", (0, 0, -bz + dw / 2), (bx, by, dw / 2)), ("front", (-bx + dw / 2, 0, 0), (dw / 2, by, bz)),
             ("back", (bx - dw / 2, 0, 0), (dw / 2, by, bz)), ("left", (0, by - dw / 2, 0), (bx, dw / 2, bz)),
             ("right", (0, -by + dw / 2, 0), (bx, dw / 2, bz))]
    gap = DRAWER["handle_gap"]
    hx = -bx - gap - 0.006
    parts += [("handle", (hx, 0, 0.0), (0.006, 0.07, 0.012)),
              ("post0", (-bx - gap / 2 - 0.003, 0.064, 0.0), (gap / 2 + 0.003, 0.006, 0.008)),
              ("post1", (-bx - gap / 2 - 0.003, -0.064, 0.0), (gap / 2 + 0.003, 0.006, 0.008))]
    for gname, loc, size in parts:
        add_to_dict(box, geom_types="box", geom_locations=loc, geom_quats=(1, 0, 0, 0), geom_sizes=size,
                    geom_names=gname, geom_rgbas=COLORS["grey"] if gname in ("handle", "post0", "post1") else COLORS["blue"],
                    geom_frictions=(1, 0.005, 0.0001))
    box.update(name="drawer", total_size=(bx + gap + 0.012, by, bz), locations_relative_to_center=True,
               obj_types="all", density=200, joints=None)
    box = CompositeObject(**box)
    # drawer floor sits 4 mm above the cabinet bottom so the two never rub; the slide joint carries it
    drawer_pos = np.array([-(cx - bx) + w, 0, -cz + w + 0.004 + bz])
    slide = {"name": "slide", "type": "slide", "axis": "-1 0 0", "limited": "true",
             "range": f"0 {DRAWER['travel']}", "damping": "8", "frictionloss": "1.0", "armature": "0.5"}
    return CompositeBodyObject(name=name, objects=[shell, box], object_locations=[np.zeros(3), drawer_pos],
                               object_parents=[None, shell.root_body], joints=None,
                               body_joints={box.root_body: [slide]})


def lidbox_fixture(name="box"):
    """Open-top box whose flat lid slides sideways (+y) on a slide joint; a knob on the lid gives the gripper
    something to push. qpos = how far the lid has slid open."""
    ox, oy, oz = LIDBOX["outer"]
    base = _walled_box("base", (ox, oy, oz), LIDBOX["wall"], "wood", 1000, joints=None)
    k = LIDBOX["knob"]
    lid = {}
    lt = 0.005
    add_to_dict(lid, geom_types="box", geom_locations=(0, 0, -k), geom_quats=(1, 0, 0, 0), geom_sizes=(ox, oy, lt),
                geom_names="plate", geom_rgbas=COLORS["purple"], geom_frictions=(1, 0.005, 0.0001))
    add_to_dict(lid, geom_types="box", geom_locations=(0, -oy + 0.03, -k + lt + KNOB_HALF_H), geom_quats=(1, 0, 0, 0),
                geom_sizes=(0.03, 0.012, KNOB_HALF_H),
                geom_names="knob", geom_rgbas=COLORS["dark"], geom_frictions=(1, 0.005, 0.0001))
    lid.update(name="lid", total_size=(ox, oy, k + lt), locations_relative_to_center=True, obj_types="all",
               density=200, joints=None)
    lid = CompositeObject(**lid)
    lid_pos = np.array([0, 0, oz + 0.001 + lt + k])
    slide = {"name": "slide", "type": "slide", "axis": "0 1 0", "limited": "true", "range": f"0 {LIDBOX['travel']}",
             "damping": "8", "frictionloss": "1.0", "armature": "0.5"}
    return CompositeBodyObject(name=name, objects=[base, lid], object_locations=[np.zeros(3), lid_pos],
                               object_parents=[None, base.root_body], joints=None, body_joints={lid.root_body: [slide]})


FIXTURES = {"bin": bin_fixture, "plate": plate_fixture, "cabinet": drawer_fixture, "box": lidbox_fixture}
