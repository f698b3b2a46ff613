"""The perception networks of camera policies (issue 27): every object's pose from the agent view and the wrist
camera.

The per-object-token teacher succeeds from exact object rows (76.4%) and still succeeds with about a centimetre of
error in them, nothing at 3 cm (experiments/probes/object_noise_tolerance.py); the pixel policies' image tokens
place objects at 5-7 cm. Their tokens come from a stride-16 stem (one token per 16 x 16 patch, one object's width),
so a position finer than a patch must be coded in the features. This stage keeps the resolution instead: a small
CNN at stride 4 ends in K heatmaps whose spatial softmax gives K keypoints in image coordinates (robomimic's default
image encoder; Levine et al. 2016), sub-pixel by construction, and an MLP maps both cameras' keypoints, the
proprioception and the task to each object slot's position, orientation and joint. It is trained on the
simulator's object rows alone (a regression, no behaviour cloning: training/perception.py); at test time it reads
only pixels, proprioception and the task's instruction. models/compose.py puts a stage inside an object-token policy.

Its output is a full obs["objects"] table (`rows`): the kind and has-joint columns are the task's own (read from the
demonstrations per instruction; they name which objects the task has, as the instruction does), position relative
to the hand is the predicted position minus the hand's (proprioception). The agent camera's geometry is the
scene's (suites/libero_long/camera.py): the slot head reads keypoints back onto its table plane.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn as nn
from safetensors.torch import load_file, save_file

from suites.libero_long.camera import TABLE_Z, camera_basis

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


def save_perception(path, model: ObjectPerception, record: dict) -> None:
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path / "perception.safetensors"))
    (path / "perception.json").write_text(json.dumps({"config": model.cfg, "record": record}, indent=2))


def load_perception(path) -> ObjectPerception:
    path = Path(path)
    for f in ("perception.json", "perception.safetensors"):
        if not (path / f).is_file():
            raise FileNotFoundError(f"{path / f} missing; valid: a folder `python -m training.perception` wrote "
                                    "(perception.json and perception.safetensors)")
    model = ObjectPerception(json.loads((path / "perception.json").read_text())["config"])
    model.load_state_dict(load_file(str(path / "perception.safetensors")))
    return model.eval()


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
        raise ValueError(f"--init {path}: not a stage of this architecture (missing {missing}, unexpected "
                         f"{unexpected}); valid: a stage training.perception wrote")
    return missing
