"""The one camera basis (suites/libero_long/camera.py): the simulator's camera is aimed through it (env.py) and a
point lands where the projection through the same basis says; the basis is right-handed and looks at its target."""
import mujoco
import numpy as np

from suites.libero_long.camera import AGENTVIEW, camera_basis, project_agent
from suites.libero_long.env import _aim_camera


def test_the_basis_looks_at_its_target_with_the_table_level():
    eye, (right, up, fwd), tan = camera_basis(AGENTVIEW)
    to_target = np.asarray(AGENTVIEW["lookat"]) - eye
    assert np.allclose(fwd, to_target / np.linalg.norm(to_target))
    assert np.allclose(np.cross(right, up), -fwd) and abs(right[2]) < 1e-12 and up[2] > 0   # no roll, z up
    assert np.isclose(tan, np.tan(np.radians(AGENTVIEW["fovy"]) / 2))
    assert np.allclose(project_agent(np.asarray(AGENTVIEW["lookat"]), AGENTVIEW, 16), 0, atol=1e-6)   # the centre


def test_project_agent_lands_where_mujoco_renders_the_point():
    """A red ball seen through the camera env.py aims (the suite's agent view) is drawn where the projection puts its
    centre, within half a pixel, at three places; a point behind the camera projects to inf."""
    m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><camera name="c"/><body mocap="true"><geom '
                                       'type="sphere" size="0.02" rgba="1 0 0 1"/></body></worldbody></mujoco>')
    d = mujoco.MjData(m)
    _aim_camera(m, 0, AGENTVIEW)
    n = 96
    r = mujoco.Renderer(m, n, n)
    try:
        for pos in ([-0.1, 0.0, 0.82], [0.05, 0.25, 0.85], [-0.3, -0.2, 0.9]):
            d.mocap_pos[0] = pos
            mujoco.mj_forward(m, d)
            r.update_scene(d, camera="c")
            img = r.render().astype(int)
            ys, xs = np.nonzero(img[..., 0] > img[..., 1] + 40)
            g = project_agent(np.array(pos), AGENTVIEW, n)                # grid units over n cells = pixels
            assert np.allclose((g + 1) * (n - 1) / 2, [xs.mean(), ys.mean()], atol=0.5), pos
    finally:
        r.close()
    assert np.isinf(project_agent(np.array([1.0, 0.0, 1.5]), AGENTVIEW, n)).all()
