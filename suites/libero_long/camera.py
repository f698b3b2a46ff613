"""The agent-view camera of the LIBERO-Long-like scene as geometry: where it is aimed, its basis, where a world point
lands in its frames, and the plane the tasks' objects rest on.

One basis serves both sides: env.py aims the simulator's camera with it, and the perception stage
(models/perception.py) projects its training targets and reads keypoints back onto the table with it. numpy only,
so a network can read the scene's camera without importing the simulator (env.py and scene.py import robosuite).
"""
from __future__ import annotations

import numpy as np

# robosuite's agentview sees a 0.8 m table; this layout is 1.2 m wide, so env.py aims a front camera over the workspace
AGENTVIEW_POS, AGENTVIEW_LOOKAT, AGENTVIEW_FOVY = (0.42, 0.0, 1.40), (-0.1, 0.0, 0.82), 60.0
AGENTVIEW = {"pos": AGENTVIEW_POS, "lookat": AGENTVIEW_LOOKAT, "fovy": AGENTVIEW_FOVY}

# m: about where the tasks' objects rest (scene.TABLE_TOP, 0.8, plus an object's half height); the perception stage
# reads slot keypoints back onto this plane, and perception_pixels_v5 was trained with it: a constant, not a setting
TABLE_Z = 0.83


def camera_basis(camera: dict) -> tuple[np.ndarray, np.ndarray, float]:
    """A camera as a render record's "agentview" names it (pos, lookat, vertical fovy in degrees): its eye (3,), its
    right, up and forward unit vectors (3, 3) and tan(fovy / 2). Up is the world's z as seen from the camera."""
    eye = np.asarray(camera["pos"], float)
    fwd = np.asarray(camera["lookat"], float) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return eye, np.stack([right, up, fwd]), float(np.tan(np.radians(camera["fovy"]) / 2))


def project_agent(pos: np.ndarray, camera: dict, cells: int) -> np.ndarray:
    """World positions (..., 3) -> the agent view's image coordinates (..., 2) in a spatial softmax's grid units over
    `cells` cells per side (x right, y down; -1 and 1 are the first and last cells' centres) for `camera`
    (camera_basis; square frames). Points behind the camera give inf."""
    eye, (right, up, fwd), tan = camera_basis(camera)
    q = np.asarray(pos, float) - eye
    z = q @ fwd
    z = np.where(z > 1e-6, z, np.nan)
    uv = np.stack([q @ right, -(q @ up)], -1) / (tan * z[..., None])
    return np.nan_to_num(uv / (1 - 1 / cells), nan=np.inf).astype(np.float32)
