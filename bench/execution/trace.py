"""Rerun traces, one `.rrd` per episode: the instruction, actions, the end-effector path in 3-D, the camera stream,
per decode the iterations, latency and fixed tokens as time series, and each decode's Jacobi trajectory as an image
(iteration x position; green where a token already equals its final value, blue where it is also a fixed token, grey
where it is still wrong), as the seed's Figure 4 draws it. A default blueprint lays these out."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from bench.execution.metrics import token_masks

WRONG, RIGHT, FIXED = (150, 150, 150), (60, 180, 75), (40, 90, 220)


def trajectory_image(traj: np.ndarray, passes: int, scale: int = 6) -> np.ndarray:
    """(R+1, n) tokens -> RGB image (rows = passes 0..passes, columns = positions), each cell scale x scale."""
    tr = traj[: passes + 1]
    correct, kept, wrong_before = token_masks(tr)
    img = np.empty((*tr.shape, 3), np.uint8)
    img[:] = WRONG
    img[correct] = RIGHT
    img[kept & wrong_before] = FIXED          # final value reached and kept while an earlier position is wrong
    return np.repeat(np.repeat(img, scale, 0), scale, 1)


def blueprint(has_camera: bool) -> rrb.Blueprint:
    right = [rrb.TimeSeriesView(origin="decode", name="decode: iterations, latency, fixed tokens"),
             rrb.TimeSeriesView(origin="action", name="actions")]
    left = [rrb.Spatial3DView(origin="world", name="end-effector path"),
            rrb.Spatial2DView(origin="decode/jacobi_trajectory", name="Jacobi trajectory (pass x position)")]
    if has_camera:
        left.append(rrb.Spatial2DView(origin="camera", name="camera"))
    return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*left), rrb.Vertical(*right, rrb.TextDocumentView(
        origin="instruction", name="instruction"))), collapse_panels=True)


class EpisodeTrace:
    def __init__(self, path: str | Path, episode_id: str, instruction: str, meta: dict, has_camera: bool):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream("vla-decode-bench", recording_id=episode_id)
        self.rec.save(str(path))                 # the sink first, then log
        self.rec.send_blueprint(blueprint(has_camera))
        self.rec.log("instruction", rr.TextDocument(instruction + "\n\n" + "\n".join(
            f"{k}: {v}" for k, v in meta.items())), static=True)
        self.path: list[np.ndarray] = []

    def step(self, t: int, obs: dict, action: np.ndarray) -> None:
        r = self.rec
        r.set_time("step", sequence=t)
        r.log("action", rr.Scalars(np.asarray(action, dtype=np.float64)))
        self.path.append(np.asarray(obs["eef_pos"], dtype=np.float32))
        r.log("world/eef", rr.Points3D(self.path[-1][None], radii=0.01))
        if "image" in obs:
            r.log("camera", rr.Image(obs["image"]))
        if "wrist_image" in obs:
            r.log("wrist_camera", rr.Image(obs["wrist_image"]))

    def decode(self, t: int, rec: dict) -> None:
        r = self.rec
        r.set_time("step", sequence=t)
        r.log("decode/iterations", rr.Scalars(float(rec["iterations"])))
        r.log("decode/latency_ms", rr.Scalars(1e3 * rec["latency_s"]))
        r.log("decode/fixed_tokens", rr.Scalars(float(rec["fixed_tokens"])))
        r.log("decode/fixed_by_input", rr.Scalars(float(rec.get("fixed_by_input", 0))))
        if rec.get("trajectory") is not None:
            r.log("decode/jacobi_trajectory", rr.Image(trajectory_image(rec["trajectory"], rec["iterations"])))
            r.log("decode/tokens", rr.Tensor(rec["trajectory"][: rec["iterations"] + 1],
                                             dim_names=["pass", "position"]))

    def close(self, success: bool, error: str | None) -> None:
        if len(self.path) > 1:     # the whole path once (logging the growing path every step would cost O(T^2))
            self.rec.log("world/eef_path", rr.LineStrips3D([np.stack(self.path)]), static=True)
        self.rec.log("outcome", rr.TextLog(f"success={success}" + (f" error={error}" if error else "")))
        self.rec.flush()
        self.rec.disconnect()


def entity_paths(path: str | Path) -> set[str]:
    """Entity paths of an .rrd, read back with Rerun's own reader (what the tests check)."""
    summary = RrdReader(str(path)).store().summary()
    return {line.split()[0] for line in str(summary).splitlines() if line.startswith("/")}
