"""The perception networks (models/perception.py): keypoints where the heat is, object rows built as the suite builds
them, a save/load round trip, --init's weight carrying (FiLM, slot maps and the slot head start as the stage they grow
from), the table read-back, and that the network can learn where an object is from pixels."""
import json

import numpy as np
import pytest
import torch

from models.perception import ObjectPerception, SpatialSoftmax, init_from, load_perception, save_perception
from suites.libero_long.camera import AGENTVIEW, TABLE_Z, project_agent


def _cfg(size=32, slots=3):
    return {"image_size": size, "wrist_size": size, "slots": slots, "keypoints": 4, "width": 8, "hidden": 32,
            "instructions": ["put the cube in", "open the drawer"], "kinds": [[3, 5, 0], [2, 0, 0]],
            "has_joint": [[0, 1, 0], [1, 0, 0]]}


def test_spatial_softmax_finds_the_peak_and_splits_between_two():
    ss = SpatialSoftmax(2, 8, 8)
    with torch.no_grad():
        ss.log_temp.fill_(5.0)                        # sharp: the expectation sits on the maximum
    heat = torch.zeros(1, 2, 8, 8)
    heat[0, 0, 2, 6] = 10.0                            # row 2, column 6
    heat[0, 1, 4, 1] = heat[0, 1, 4, 2] = 10.0         # two equal peaks side by side: halfway, finer than a cell
    kp = ss(heat)[0]
    grid = torch.linspace(-1, 1, 8)
    assert torch.allclose(kp[0], torch.stack([grid[6], grid[2]]), atol=1e-4)
    assert torch.allclose(kp[1], torch.stack([(grid[1] + grid[2]) / 2, grid[4]]), atol=1e-4)


def test_rows_are_the_suites_columns_and_bad_inputs_are_named():
    torch.manual_seed(0)
    m = ObjectPerception(_cfg()).eval()
    img = torch.randint(0, 255, (2, 32, 32, 3), dtype=torch.uint8)
    proprio = torch.randn(2, 9)
    rows = m.rows(img, img, proprio, torch.tensor([0, 1]))
    assert rows.shape == (2, 3, 13)
    assert rows[0, :, 0].tolist() == [3, 5, 0] and rows[1, :, 0].tolist() == [2, 0, 0]   # the task's kinds
    assert (rows[0, 2] == 0).all() and (rows[1, 1:] == 0).all()                          # empty slots stay empty
    assert torch.allclose(rows[0, :2, 8:11], rows[0, :2, 1:4] - proprio[0, :3])          # pos - eef
    assert rows[0, 0, 11] == 0 and rows[0, 0, 12] == 0 and rows[0, 1, 12] == 1           # joint only where one is
    assert m.task_index("open the drawer") == 1
    with pytest.raises(ValueError, match="not one of the perception stage's tasks; valid"):
        m.task_index("stack the cubes")
    with pytest.raises(ValueError, match=r"expects \(32, 32, 3\) uint8"):
        m.rows(img[:, :16], img, proprio, torch.tensor([0, 1]))


@pytest.mark.parametrize("film", [False, True])
def test_save_and_load_give_the_same_rows(tmp_path, film):
    torch.manual_seed(1)
    m = ObjectPerception(_cfg() | {"film": film}).eval()
    with torch.no_grad():
        m.pose_mean.fill_(0.3)
        if film:                                  # task-conditioned maps: another task, other keypoints
            m.agent.film.weight.normal_(0, 0.5)
            img = torch.randint(0, 255, (1, 32, 32, 3), dtype=torch.uint8)
            cond = m.task(torch.tensor([0, 1]))
            kp = m.agent(img.expand(2, -1, -1, -1), cond)
            assert not torch.allclose(kp[0], kp[1])
    save_perception(tmp_path / "p", m, {"note": "test"})
    back = load_perception(tmp_path / "p")
    img = torch.randint(0, 255, (1, 32, 32, 3), dtype=torch.uint8)
    args = (img, img, torch.randn(1, 9), torch.tensor([0]))
    assert torch.equal(m.rows(*args), back.rows(*args))
    with pytest.raises(FileNotFoundError, match="perception.json missing"):
        load_perception(tmp_path / "nothing")


def test_init_from_a_plain_stage_adds_film_at_zero_and_refuses_other_tasks(tmp_path):
    """--init: a FiLM stage started from a plain one reads the same rows until FiLM trains; other tasks are refused."""
    torch.manual_seed(2)
    plain = ObjectPerception(_cfg()).eval()
    with torch.no_grad():
        plain.pose_mean.fill_(0.2), plain.agent.net[0].weight.mul_(3)
    save_perception(tmp_path / "p", plain, {"note": "test"})
    filmed = ObjectPerception(_cfg() | {"film": True}).eval()
    init_from(filmed, tmp_path / "p")
    img = torch.randint(0, 255, (2, 32, 32, 3), dtype=torch.uint8)
    args = (img, img, torch.randn(2, 9), torch.tensor([0, 1]))
    assert torch.equal(filmed.rows(*args), plain.rows(*args))
    with torch.no_grad():
        filmed.agent.film.weight.normal_(0, 0.5)
    assert not torch.equal(filmed.rows(*args), plain.rows(*args))
    other = ObjectPerception(_cfg() | {"instructions": ["put the cube in", "stack the cubes"]})
    with pytest.raises(ValueError, match="instructions differ .* valid: a stage of the same tasks"):
        init_from(other, tmp_path / "p")


def test_slot_maps_start_as_the_plain_stage_and_give_one_keypoint_per_slot(tmp_path):
    """--slot-maps --init PLAIN: the head grows by zero columns, so the rows are the plain stage's until it trains;
    the agent view gives one keypoint per slot of each sample's own task."""
    torch.manual_seed(3)
    plain = ObjectPerception(_cfg()).eval()
    save_perception(tmp_path / "p", plain, {"note": "test"})
    slotted = ObjectPerception(_cfg() | {"slot_maps": True}).eval()
    init_from(slotted, tmp_path / "p")
    img = torch.randint(0, 255, (2, 32, 32, 3), dtype=torch.uint8)
    args = (img, img, torch.randn(2, 9), torch.tensor([0, 1]))
    assert torch.allclose(slotted.rows(*args), plain.rows(*args), atol=1e-5)
    pose, xy = slotted(*args, slot_xy=True)
    assert pose.shape == (2, 3, 8) and xy.shape == (2, 3, 2) and xy.abs().max() <= 1
    with torch.no_grad():
        slotted.agent.slot_softmax.log_temp.fill_(4.0)
    heat = torch.zeros(2, 6, 8, 8)                   # (tasks x slots) maps: only map 4 (task 1, slot 1) has a peak
    heat[:, 4, 0, 7] = 5.0                           # top right
    slotted.agent.slot_maps[-1].register_forward_hook(lambda mod, inp, out: heat)
    _, xy = slotted(*args, slot_xy=True)
    assert torch.allclose(xy[1, 1], torch.tensor([1.0, -1.0]), atol=1e-3)
    assert torch.allclose(xy[0], torch.zeros(3, 2), atol=1e-3)              # task 0 reads maps 0-2: flat, centre


def test_slot_head_starts_at_zero_and_reads_a_keypoint_back_onto_the_table(tmp_path):
    """--slot-head --init SLOTTED: the rows are the slotted stage's until it trains; on_table inverts project_agent
    for a point on the table plane."""
    torch.manual_seed(4)
    cam = json.loads(json.dumps(AGENTVIEW))             # as render records hold it: lists, not tuples
    slotted = ObjectPerception(_cfg() | {"slot_maps": True, "agent_camera": cam}).eval()
    with torch.no_grad():
        slotted.pose_mean[:2] = torch.tensor([-0.05, 0.02])
        slotted.pose_std[:2] = 0.2
    save_perception(tmp_path / "s", slotted, {"note": "test"})
    headed = ObjectPerception(slotted.cfg | {"slot_head": True}).eval()
    init_from(headed, tmp_path / "s")
    img = torch.randint(0, 255, (2, 32, 32, 3), dtype=torch.uint8)
    args = (img, img, torch.randn(2, 9), torch.tensor([0, 1]))
    assert torch.equal(headed.rows(*args), slotted.rows(*args))
    with torch.no_grad():
        headed.slot_head[-1].bias.fill_(0.1)
    assert not torch.allclose(headed.rows(*args), slotted.rows(*args))
    world = np.array([[-0.2, 0.3, TABLE_Z], [0.1, -0.25, TABLE_Z]])
    xy = torch.from_numpy(project_agent(world, cam, 8))
    back = headed.on_table(xy) * headed.pose_std[:2] + headed.pose_mean[:2]
    assert torch.allclose(back, torch.from_numpy(world[:, :2]).float(), atol=1e-4)
    with pytest.raises(ValueError, match="slot_head needs slot_maps"):
        ObjectPerception(_cfg() | {"slot_head": True})


@pytest.mark.parametrize("film", [False, True])
def test_it_learns_where_a_square_is_from_the_pixels(film):
    """A red 4 x 4 square at a random place on a grey frame; the stage must read its position (slot 0's x, y)."""
    torch.manual_seed(0)
    g = np.random.default_rng(0)
    m = ObjectPerception(_cfg(slots=1) | {"kinds": [[1], [1]], "has_joint": [[0], [0]], "film": film})

    def batch(n):
        img = np.full((n, 32, 32, 3), 128, np.uint8)
        xy = g.integers(2, 26, (n, 2))
        for i, (x, y) in enumerate(xy):
            img[i, y:y + 4, x:x + 4] = (255, 0, 0)
        target = torch.zeros(n, 1, 8)
        target[:, 0, :2] = torch.from_numpy((xy - 14) / 7.0).float()
        return torch.from_numpy(img), target

    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    test_img, test_t = batch(64)
    args = (torch.zeros(64, 9), torch.zeros(64, dtype=torch.long))

    def err():
        with torch.no_grad():
            return (m(test_img, test_img, *args)[:, 0, :2] - test_t[:, 0, :2]).abs().mean().item()
    first = err()
    for _ in range(150):
        img, t = batch(32)
        loss = (m(img, img, torch.zeros(32, 9), torch.zeros(32, dtype=torch.long))[:, 0, :2] - t[:, 0, :2]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert err() < 0.25 * first                       # in pixels: from ~5 (chance) to about one
