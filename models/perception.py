"""A perception stage for camera policies (issue 27): every object's pose from the agent view and the wrist camera.

The per-object-token teacher succeeds from exact object rows (76.4%) and still succeeds with about a centimetre of
error in them, nothing at 3 cm (experiments/probes/object_noise_tolerance.py); the pixel policies' image tokens place objects
at 5-7 cm. Their tokens come from a stride-16 stem (one token per 16 x 16 patch, one object's width), so a position
finer than a patch must be coded in the features. This stage keeps the resolution instead: a small CNN at stride 4
ends in K heatmaps whose spatial softmax gives K keypoints in image coordinates (robomimic's default image encoder;
Levine et al. 2016), sub-pixel by construction, and an MLP maps both cameras' keypoints, the proprioception and the
task to each object slot's position, orientation and joint. Trained on the simulator's object rows alone (a
regression, no behaviour cloning); at test time it reads only pixels, proprioception and the task's instruction.

    python -m models.perception --data A.hdf5,B.hdf5 --out models/checkpoints/libero_long/perception --steps 6000
    python -m models.perception compose --teacher models/checkpoints/libero_long/teacher \
        --perception models/checkpoints/libero_long/perception --out models/checkpoints/libero_long/teacher_perceived

Its output is a full obs["objects"] table (`rows`): the kind and has-joint columns are the task's own (read from the
demonstrations per instruction; they name which objects the task has, as the instruction does), position relative
to the hand is the predicted position minus the hand's (proprioception).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

POSE = [0, 1, 2, 3, 4, 5, 6, 10]     # of an object row's numbers (row[1:]): pos(3), quat(4), joint
EEF = slice(0, 3)                     # proprio: eef pos(3), eef quat(4), gripper(2)


class SpatialSoftmax(nn.Module):
    """(B, K, H, W) heatmaps -> (B, K, 2) expected (x, y) in [-1, 1], a learned temperature per map."""

    def __init__(self, k: int, h: int, w: int):
        super().__init__()
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        self.register_buffer("grid", torch.stack([xs.flatten(), ys.flatten()], -1))   # (H*W, 2)
        self.log_temp = nn.Parameter(torch.zeros(k))

    def forward(self, heat: torch.Tensor) -> torch.Tensor:
        p = torch.softmax(heat.flatten(2) * self.log_temp.exp()[:, None], -1)      # (B, K, H*W)
        return p @ self.grid


FILM_AT = (11, 14)     # CameraKeypoints.net: after the activations of its last two blocks (at stride 4)


class CameraKeypoints(nn.Module):
    """(B, H, W, 3) uint8 frame -> (B, 3K) features: K keypoints (x, y) at stride 4 and K mean activations.

    `film`: the last two blocks are scaled and shifted per channel by the task (FiLM, from a `film`-wide task
    vector), so a heatmap can be "this task's lemon" rather than "anything yellow", which the robot's base also is:
    a spatial softmax over a map with two peaks returns their mean."""

    def __init__(self, size: int, k: int = 32, width: int = 32, film: int = 0, slot_maps: int = 0):
        super().__init__()
        if size % 4:
            raise ValueError(f"frame size {size} is not a multiple of 4; valid: 64, 128, ...")
        c = width // 2

        def block(i, o, s):
            return [nn.Conv2d(i, o, 3, s, 1), nn.GroupNorm(4, o), nn.GELU()]
        self.net = nn.Sequential(*block(5, c, 2), *block(c, c, 1), *block(c, width, 2), *block(width, width, 1),
                                 *block(width, width, 1), nn.Conv2d(width, k, 1))
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")
        self.register_buffer("coords", torch.stack([xs, ys])[None])                 # CoordConv: absolute position
        self.softmax = SpatialSoftmax(k, size // 4, size // 4)
        self.size = size
        self.film = None
        self.slot_maps = None
        if slot_maps:   # SlotMaps: a wider view (dilated blocks) of the same features, one heatmap per (task, slot)
            self.slot_maps = nn.Sequential(nn.Conv2d(width, width, 3, 1, 2, dilation=2), nn.GroupNorm(4, width),
                                           nn.GELU(), nn.Conv2d(width, width, 3, 1, 4, dilation=4),
                                           nn.GroupNorm(4, width), nn.GELU(), nn.Conv2d(width, slot_maps, 1))
            self.slot_softmax = SpatialSoftmax(slot_maps, size // 4, size // 4)
        if film:
            self.film = nn.Linear(film, 2 * len(FILM_AT) * width)
            nn.init.zeros_(self.film.weight), nn.init.zeros_(self.film.bias)      # starts as the plain network

    def forward(self, img: torch.Tensor, cond: torch.Tensor | None = None,
                maps: torch.Tensor | None = None) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """-> (B, 3K) features; with the slot branch and `maps` (B, S) indices of its heatmaps, also (B, S, 2) those
        maps' keypoints (one per object slot of the sample's task)."""
        if img.shape[1:] != (self.size, self.size, 3):
            raise ValueError(f"frame is {tuple(img.shape[1:])}, the perception stage expects "
                             f"({self.size}, {self.size}, 3) uint8")
        x = img.permute(0, 3, 1, 2).float() / 127.5 - 1.0
        x = torch.cat([x, self.coords.expand(len(x), -1, -1, -1)], 1).contiguous(memory_format=torch.channels_last)
        g = None if self.film is None else self.film(cond).view(len(x), len(FILM_AT), 2, -1, 1, 1)
        for i, m in enumerate(self.net[:-1]):
            x = m(x)
            if g is not None and i in FILM_AT:
                j = FILM_AT.index(i)
                x = x * (1 + g[:, j, 0]) + g[:, j, 1]
        heat = self.net[-1](x)
        out = torch.cat([self.softmax(heat).flatten(1), heat.mean((2, 3))], 1)
        if self.slot_maps is None or maps is None:
            return out
        sheat = self.slot_maps(x)                                                  # (B, tasks * slots, h, w)
        sheat = sheat.gather(1, maps[..., None, None].expand(-1, -1, *sheat.shape[2:]))
        temp = self.slot_softmax.log_temp.exp()[maps][..., None]
        p = torch.softmax(sheat.flatten(2) * temp, -1)
        return out, p @ self.slot_softmax.grid


class ObjectPerception(nn.Module):
    """Agent view + wrist frames, proprioception and a task index -> every slot's normalised pose numbers."""

    def __init__(self, cfg: dict):
        super().__init__()
        self.cfg = cfg
        slots, k = cfg["slots"], cfg["keypoints"]
        film = 64 if cfg.get("film") else 0
        self.slot_maps = bool(cfg.get("slot_maps"))
        self.agent = CameraKeypoints(cfg["image_size"], k, cfg["width"], film,
                                     slots * len(cfg["instructions"]) if self.slot_maps else 0)
        self.wrist = CameraKeypoints(cfg["wrist_size"], k, cfg["width"], film)
        self.task = nn.Embedding(len(cfg["instructions"]), 64)
        h = cfg["hidden"]
        # the slot keypoints (x, y per slot) come last in the head's input: init_from grows a plain stage's head
        # by zero columns, so such a stage starts as the plain one
        self.head = nn.Sequential(nn.Linear(6 * k + 64 + 9 + 2 * slots * self.slot_maps, h), nn.GELU(),
                                  nn.Linear(h, h), nn.GELU(), nn.Linear(h, slots * len(POSE)))
        self.slot_head = None
        if cfg.get("slot_head"):   # per slot: its keypoint, that keypoint read back onto the table, the head's pose
            if not self.slot_maps or "agent_camera" not in cfg:
                raise ValueError("slot_head needs slot_maps and agent_camera; valid: --slot-head with --slot-maps")
            self.slot_head = nn.Sequential(nn.Linear(2 + 2 + len(POSE) + 64 + slots + 9, 256), nn.GELU(),
                                           nn.Linear(256, 256), nn.GELU(), nn.Linear(256, len(POSE)))
            nn.init.zeros_(self.slot_head[-1].weight), nn.init.zeros_(self.slot_head[-1].bias)   # starts as head
            eye, basis, tan = camera_basis(cfg["agent_camera"])
            basis[:2] *= tan                 # a keypoint (u, v) is the ray u right - v up + forward, scaled
            self.register_buffer("cam_eye", torch.tensor(eye, dtype=torch.float32), persistent=False)
            self.register_buffer("cam_basis", torch.tensor(basis, dtype=torch.float32), persistent=False)
        for name, n in (("pose_mean", len(POSE)), ("pose_std", len(POSE)), ("proprio_mean", 9), ("proprio_std", 9)):
            self.register_buffer(name, torch.zeros(n) if "mean" in name else torch.ones(n))
        self.register_buffer("kinds", torch.tensor(cfg["kinds"], dtype=torch.float32))          # (tasks, slots)
        self.register_buffer("has_joint", torch.tensor(cfg["has_joint"], dtype=torch.float32))  # (tasks, slots)

    def task_index(self, instruction: str) -> int:
        try:
            return self.cfg["instructions"].index(instruction)
        except ValueError:
            raise ValueError(f"instruction {instruction!r} is not one of the perception stage's tasks; valid: "
                             f"{self.cfg['instructions']}") from None

    def forward(self, image, wrist_image, proprio, task, slot_xy: bool = False):
        """-> (B, slots, 8) normalised [pos(3), quat(4), joint]; `slot_xy`: also (B, slots, 2) the agent view's slot
        keypoints (the training target of project_agent)."""
        pr = (proprio.float() - self.proprio_mean) / self.proprio_std
        t = self.task(task)
        cond = t if self.cfg.get("film") else None
        xy = None
        if self.slot_maps:
            s = self.cfg["slots"]
            agent, xy = self.agent(image, cond, task[:, None] * s + torch.arange(s, device=task.device))
            parts = [agent, self.wrist(wrist_image, cond), t, pr, xy.flatten(1)]
        else:
            parts = [self.agent(image, cond), self.wrist(wrist_image, cond), t, pr]
        pose = self.head(torch.cat(parts, 1)).view(len(t), self.cfg["slots"], len(POSE))
        if self.slot_head is not None:
            n, s = pose.shape[:2]
            inp = [xy, self.on_table(xy), pose, t[:, None].expand(-1, s, -1),
                   torch.eye(s, device=pose.device).expand(n, -1, -1), pr[:, None].expand(-1, s, -1)]
            pose = pose + self.slot_head(torch.cat(inp, -1))
        return (pose, xy) if slot_xy else pose

    def on_table(self, xy: torch.Tensor) -> torch.Tensor:
        """Agent-view keypoints (..., 2) in grid units -> where their rays meet the plane z = TABLE_Z, (x, y) in the
        head's normalised units (a resting object's position to about its height's parallax)."""
        uv = xy * (1 - 1 / (self.cfg["image_size"] // 4))
        ray = uv[..., :1] * self.cam_basis[0] - uv[..., 1:] * self.cam_basis[1] + self.cam_basis[2]
        lam = (TABLE_Z - self.cam_eye[2]) / ray[..., 2:].clamp_max(-1e-3)          # rays point down to the table
        p = self.cam_eye[:2] + lam * ray[..., :2]
        return (p - self.pose_mean[:2]) / self.pose_std[:2]

    @torch.no_grad()
    def rows(self, image, wrist_image, proprio, task) -> torch.Tensor:
        """-> (B, slots, 13) obs["objects"] rows: kind, pos(3), quat(4), pos - eef(3), joint, has_joint."""
        pose = self(image, wrist_image, proprio, task) * self.pose_std + self.pose_mean
        kind, joint = self.kinds[task], self.has_joint[task]
        rel = pose[..., 0:3] - proprio[:, None, EEF].float()
        out = torch.cat([kind[..., None], pose[..., 0:7], rel, pose[..., 7:8] * joint[..., None], joint[..., None]], -1)
        return out * (kind > 0)[..., None]


def camera_basis(camera: dict) -> tuple[np.ndarray, np.ndarray, float]:
    """The camera `_aim_camera` aims (a render record's "agentview": pos, lookat, vertical fovy): its eye (3,), its
    right, up and forward unit vectors (3, 3) and tan(fovy / 2)."""
    eye = np.asarray(camera["pos"], float)
    fwd = np.asarray(camera["lookat"], float) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return eye, np.stack([right, up, fwd]), float(np.tan(np.radians(camera["fovy"]) / 2))


def project_agent(pos: np.ndarray, camera: dict, cells: int) -> np.ndarray:
    """World positions (..., 3) -> the agent view's image coordinates (..., 2) in SpatialSoftmax's grid units (x
    right, y down; -1 and 1 are the first and last cells' centres) for `camera` (camera_basis; square frames).
    Points behind the camera give inf."""
    eye, (right, up, fwd), tan = camera_basis(camera)
    q = np.asarray(pos, float) - eye
    z = q @ fwd
    z = np.where(z > 1e-6, z, np.nan)
    uv = np.stack([q @ right, -(q @ up)], -1) / (tan * z[..., None])
    return np.nan_to_num(uv / (1 - 1 / cells), nan=np.inf).astype(np.float32)


TABLE_Z = 0.83     # m: about where the tasks' objects rest; slot keypoints are read back onto this plane


def save_perception(path, model: ObjectPerception, record: dict) -> None:
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path / "perception.safetensors"))
    (path / "perception.json").write_text(json.dumps({"config": model.cfg, "record": record}, indent=2))


def load_perception(path) -> ObjectPerception:
    path = Path(path)
    for f in ("perception.json", "perception.safetensors"):
        if not (path / f).is_file():
            raise FileNotFoundError(f"{path / f} missing; valid: a folder `python -m models.perception` wrote "
                                    "(perception.json and perception.safetensors)")
    model = ObjectPerception(json.loads((path / "perception.json").read_text())["config"])
    model.load_state_dict(load_file(str(path / "perception.safetensors")))
    return model.eval()


def with_perception(model, stage: ObjectPerception, instr_tok):
    """An object-token TokenModel -> the same weights with `stage` inside it (ModelConfig.perceive), frozen: its
    object rows come from the frames. The stage's tasks are matched by this model's instruction tokens."""
    from models.transformer import ModelConfig, TokenModel
    if not model.cfg.object_slots:
        raise ValueError("the model reads no object rows (object_slots 0); valid: an object-token model "
                         "(models/checkpoints/libero_long/teacher, or --obs objects,proprio)")
    composed = TokenModel(ModelConfig(**{**model.cfg.to_dict(), "perceive": stage.cfg}))
    missing, unexpected = composed.load_state_dict(model.state_dict(), strict=False)
    if unexpected or any(not k.startswith("perceive") for k in missing):
        raise ValueError(f"not an object-token model of this config: missing {missing}, unexpected {unexpected}")
    composed.perceive.load_state_dict(stage.state_dict())
    composed.perceive.requires_grad_(False)
    with torch.no_grad():
        composed.perceive_instr.copy_(torch.stack([torch.as_tensor(instr_tok.encode(i))
                                                   for i in stage.cfg["instructions"]]))
    return composed.to(next(model.parameters()).dtype)


def compose(teacher, perception, out) -> Path:
    """The object-state teacher with the perception stage inside it (ModelConfig.perceive): its object rows come from
    the frames, so the checkpoint runs on pixels, proprioception and the instruction alone, with every decoder."""
    from models.checkpoint import load_checkpoint, save_checkpoint
    from training.data import render_record
    model, atok, itok, cfg = load_checkpoint(teacher)
    stage = load_perception(perception)
    composed = with_perception(model, stage, itok)
    rec = json.loads((Path(perception) / "perception.json").read_text())["record"]
    record = {"kind": "composed", "objective": "none: the policy's weights and the perception stage's, unchanged",
              "policy": {"path": str(teacher), **{k: cfg["record"].get(k) for k in ("kind", "data", "git_rev",
                                                                                    "n_demos")}},
              "perception": {"path": str(perception), **{k: rec.get(k) for k in ("data", "git_rev", "steps",
                                                                                 "train_wall_s", "history")}},
              "data": rec["data"], "render": render_record(rec["data"])}
    return save_checkpoint(out, composed.eval(), atok, itok, record)


def init_from(model: ObjectPerception, path) -> list[str]:
    """`model`'s weights and normalisation from the stage at `path`; only parameters that stage lacks (FiLM's, the
    slot branch's) keep their initial values, so an added FiLM starts as that stage. -> the names of those."""
    stage = load_perception(path)
    for key in ("instructions", "keypoints", "width", "hidden", "slots", "image_size", "wrist_size"):
        if stage.cfg[key] != model.cfg[key]:
            raise ValueError(f"--init {path}: {key} differ ({stage.cfg[key]!r} there, {model.cfg[key]!r} here); valid: "
                             "a stage of the same tasks (the same data files' instructions in order) and sizes")
    state = stage.state_dict()
    w, grown = state["head.0.weight"], model.head[0].weight
    if model.slot_maps and not stage.slot_maps and w.shape[1] < grown.shape[1]:
        state["head.0.weight"] = torch.cat([w, torch.zeros(w.shape[0], grown.shape[1] - w.shape[1])], 1)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if unexpected or any(".film." not in k and ".slot_" not in k and not k.startswith("slot_head.") for k in missing):
        raise ValueError(f"--init {path}: not a stage of this architecture (missing {missing}, unexpected {unexpected})")
    return missing


def load_frames(path, every: int):
    """Every `every`-th frame of each demonstration: agent and wrist frames, proprio, object rows, task and demo
    index per frame, plus the demonstrations' instructions in order of first appearance."""
    import h5py
    from suites.collect import load_demos
    demos = load_demos(path, obs_keys=["proprio", "objects"])
    n = sum(len(range(0, len(d["actions"]), every)) for d in demos)
    with h5py.File(demos[0]["file"], "r") as f:
        first = f["data"][demos[0]["name"]]["obs"]
        shapes = {k: first[k].shape[1:] for k in ("image", "wrist_image") if k in first}
    if len(shapes) < 2:
        raise ValueError(f"{demos[0]['file']} holds {sorted(shapes) or 'no'} frames; valid: demonstrations collected "
                         "with --wrist (agent view and wrist frames, `python -m suites.collect --image-size 128 --wrist`)")
    out = {k: np.empty((n, *s), np.uint8) for k, s in shapes.items()}
    proprio, objects, task, demo, instructions, at = [], [], [], [], [], 0
    for i, d in enumerate(demos):
        if d["instruction"] not in instructions:
            instructions.append(d["instruction"])
        with h5py.File(d["file"], "r") as f:
            obs = f["data"][d["name"]]["obs"]
            missing = [k for k in out if k not in obs]
            if missing or "objects" not in d["obs"]:
                raise ValueError(f"demo {d['name']} of {d['file']} has no {missing or ['objects']}; valid: "
                                 "demonstrations collected with --wrist (agent view and wrist frames) and object rows")
            for k in out:
                x = obs[k][()][::every]      # whole then strided: a strided read of gzip chunks is 10x slower
                out[k][at:at + len(x)] = x
        m = len(x)
        proprio.append(d["obs"]["proprio"][::every])
        objects.append(d["obs"]["objects"][::every])
        task += [instructions.index(d["instruction"])] * m
        demo += [i] * m
        at += m
    out.update(proprio=np.concatenate(proprio).astype(np.float32), objects=np.concatenate(objects),
               task=np.array(task), demo=np.array(demo))
    return out, instructions, len(demos)


def slot_errors_cm(rows, true: np.ndarray) -> np.ndarray:
    """Perceived rows against the true ones (N, slots, 13): the 3-D position error of every occupied slot, in cm."""
    occ = true[..., 0] > 0
    return 100 * np.linalg.norm((np.asarray(rows)[..., 1:4] - true[..., 1:4])[occ], axis=-1)


def position_error_cm(model: ObjectPerception, data: dict, idx: np.ndarray, batch: int = 256) -> np.ndarray:
    """Per occupied slot of the frames `idx`: the 3-D error of the predicted position, in centimetres."""
    errs = []
    model.eval()
    for s in range(0, len(idx), batch):
        j = idx[s:s + batch]
        rows = model.rows(*(torch.from_numpy(data[k][j]) for k in ("image", "wrist_image", "proprio", "task")))
        errs.append(slot_errors_cm(rows.numpy(), data["objects"][j]))
    model.train()
    return np.concatenate(errs)


def main(argv=None) -> None:
    import sys
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["compose"]:
        p = argparse.ArgumentParser(prog="python -m models.perception compose", description=compose.__doc__)
        p.add_argument("--teacher", required=True, help="an object-token checkpoint")
        p.add_argument("--perception", required=True, help="a folder this module's training wrote")
        p.add_argument("--out", required=True)
        a = p.parse_args(argv[1:])
        print(f"saved {compose(a.teacher, a.perception, a.out)}")
        return
    from training.data import object_stats, render_record
    from training.train import git_rev, split_demos
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="demonstration files with image, wrist_image and objects")
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=6000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--every", type=int, default=2, help="use every N-th frame of each demonstration")
    p.add_argument("--keypoints", type=int, default=32)
    p.add_argument("--width", type=int, default=32)
    p.add_argument("--hidden", type=int, default=512)
    p.add_argument("--film", action="store_true", help="condition both cameras' last conv blocks on the task (FiLM)")
    p.add_argument("--slot-maps", action="store_true", help="one agent-view heatmap per (task, object slot), "
                   "trained to the object's projected position (--slot-loss) and read by the head")
    p.add_argument("--slot-head", action="store_true", help="with --slot-maps: a per-slot correction of the head's "
                   "pose from that slot's keypoint and its ray's meeting with the table (starts at zero)")
    p.add_argument("--slot-loss", type=float, default=1.0, help="weight of the slot keypoints' image-plane loss")
    p.add_argument("--lr-new", type=float, help="peak lr of the parameters --init's stage lacks (default --lr)")
    p.add_argument("--init", help="start from this stage's weights and normalisation (the same tasks, keypoints and "
                   "width); parameters it lacks (--film's, which start at zero) start as new")
    p.add_argument("--val-share", type=float, default=0.05, help="held-out demonstrations (training.train's split)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--save-every", type=int, default=250, help="resumable training state every N steps (0: never)")
    p.add_argument("--state", help="training-state file (default runs/train/perception_<out folder name>.pt)")
    p.add_argument("--resume", action="store_true")
    a = p.parse_args(argv)
    torch.manual_seed(a.seed)
    torch.set_num_threads(a.threads)
    t0 = time.time()
    data, instructions, n_demos = load_frames(a.data, a.every)
    load_s = time.time() - t0
    val = split_demos(n_demos, a.val_share, a.seed)
    is_val = np.isin(data["demo"], val)
    train_idx, val_idx = np.flatnonzero(~is_val), np.flatnonzero(is_val)[::3]
    occ = data["objects"][..., 0]
    kinds = [occ[data["task"] == t][0].tolist() for t in range(len(instructions))]
    joints = [data["objects"][data["task"] == t][0, :, 12].tolist() for t in range(len(instructions))]
    cfg = {"image_size": data["image"].shape[1], "wrist_size": data["wrist_image"].shape[1],
           "slots": data["objects"].shape[1], "keypoints": a.keypoints, "width": a.width, "hidden": a.hidden,
           "film": a.film, "slot_maps": a.slot_maps, "slot_head": a.slot_head,
           "instructions": instructions, "kinds": kinds, "has_joint": joints}
    if a.slot_maps:   # the camera its image-plane targets are projected through (and --slot-head reads back)
        cams = {json.dumps(r.get("render", {}).get("agentview")) for r in render_record(a.data).values()}
        if len(cams) != 1 or "null" in cams:
            raise ValueError(f"--slot-maps: the data files' agent cameras are {sorted(cams)}; valid: files rendered "
                             "through one aimed agent view (suites.collect --image-size N)")
        cfg["agent_camera"] = json.loads(cams.pop())
    model = ObjectPerception(cfg)
    new = []        # parameters the --init stage lacks (their own lr, --lr-new)
    if a.init:      # its normalisation too: the head's outputs are in that stage's units
        new = init_from(model, a.init)
    else:
        mean, std = object_stats(data["objects"][~is_val])
        tr_pro = torch.from_numpy(data["proprio"][~is_val])
        with torch.no_grad():
            model.pose_mean.copy_(mean[POSE]), model.pose_std.copy_(std[POSE])
            model.proprio_mean.copy_(tr_pro.mean(0)), model.proprio_std.copy_(tr_pro.std(0).clamp_min(1e-3))
    groups = [[q for n, q in model.named_parameters() if (n in new) == fresh] for fresh in (False, True)]
    lrs = [a.lr, a.lr_new or a.lr]
    opt = torch.optim.AdamW([{"params": g, "lr": lr} for g, lr in zip(groups, lrs) if g], weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, [lr for g, lr in zip(groups, lrs) if g], total_steps=a.steps,
                                                pct_start=0.05)
    state_file = Path(a.state or Path("runs/train") / f"perception_{Path(a.out).name}.pt")
    step, history = 0, []
    if a.resume and state_file.is_file():
        st = torch.load(state_file, weights_only=False)
        model.load_state_dict(st["model"]), opt.load_state_dict(st["opt"]), sched.load_state_dict(st["sched"])
        step, history = st["step"], st["history"]
        print(f"resumed at step {step}")
    g = np.random.default_rng(a.seed + step)
    target_all = torch.from_numpy(data["objects"][..., 1:][..., POSE]).float()
    # loss weight per number: occupied slots only, and the joint only where the object has one
    weight_all = torch.from_numpy(data["objects"][..., 0] > 0).float()[..., None].repeat(1, 1, len(POSE))
    weight_all[..., 7] *= torch.from_numpy(data["objects"][..., 12] > 0).float()
    if a.slot_maps:   # the image-plane target: each occupied slot's projected position, where it is in the frame
        uv_all = torch.from_numpy(project_agent(data["objects"][..., 1:4], cfg["agent_camera"], cfg["image_size"] // 4))
        uv_w = (torch.from_numpy(data["objects"][..., 0] > 0) & (uv_all.abs() <= 1).all(-1)).float()   # inf fails
        uv_all = uv_all.nan_to_num(0, posinf=0, neginf=0)      # points behind the camera: weight 0, no inf * 0
    train_t0, running, running_slot = time.time(), [], []
    while step < a.steps:
        j = g.choice(train_idx, a.batch)
        pred = model(*(torch.from_numpy(data[k][j]) for k in ("image", "wrist_image", "proprio", "task")),
                     slot_xy=a.slot_maps)
        if a.slot_maps:
            pred, xy = pred
        target = (target_all[j] - model.pose_mean) / model.pose_std
        w = weight_all[j]
        loss = (F.smooth_l1_loss(pred, target, reduction="none", beta=0.1) * w).sum() / w.sum().clamp_min(1)
        if a.slot_maps:   # one cell is 1/16 of the grid at 128 px: beta a quarter cell
            e = F.smooth_l1_loss(xy, uv_all[j], reduction="none", beta=0.03).sum(-1) * uv_w[j]
            slot_term = e.sum() / uv_w[j].sum().clamp_min(1)
            loss = loss + a.slot_loss * slot_term
            running_slot.append(slot_term.item())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        step += 1
        running.append(loss.item())
        if len(val_idx) and (step % a.eval_every == 0 or step == a.steps):
            e = position_error_cm(model, data, val_idx)
            history.append({"step": step, "train_loss": float(np.mean(running)), "val_pos_median_cm":
                            float(np.median(e)), "val_pos_p90_cm": float(np.percentile(e, 90)),
                            "wall_s": round(time.time() - train_t0, 1)})
            if running_slot:
                history[-1]["train_slot_loss"] = float(np.mean(running_slot))
            running, running_slot = [], []
            print(json.dumps(history[-1]), flush=True)
        if a.save_every and (step % a.save_every == 0 or step == a.steps):
            state_file.parent.mkdir(parents=True, exist_ok=True)
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                        "step": step, "history": history}, state_file)
    record = {"data": a.data, "render": render_record(a.data), "init": a.init, "film": a.film,
              "slot_maps": a.slot_maps, "slot_head": a.slot_head, "slot_loss": a.slot_loss if a.slot_maps else None,
              "lr_new": a.lr_new,
              "n_demos": n_demos, "val_demos": val.tolist(), "frames_every": a.every,
              "train_frames": int(len(train_idx)), "steps": a.steps, "batch": a.batch, "lr": a.lr,
              "threads": a.threads, "load_s": round(load_s, 1), "train_wall_s": round(time.time() - train_t0, 1),
              "history": history, "n_params": sum(p.numel() for p in model.parameters())}
    record["git_rev"] = git_rev()
    save_perception(a.out, model, record)
    print(f"saved {a.out}")


if __name__ == "__main__":
    main()
