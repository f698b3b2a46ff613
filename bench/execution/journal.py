"""Crash-safe results: rows are appended to JSON-lines journals as each episode finishes (decode rows first, then
the episode row, so an episode counts as done only when all its rows are on disk), and compacted into Parquet
files with an atomic rename. An interrupted or crashed run keeps every finished episode; `--resume` reads the
journal, drops decode rows of episodes that never finished, and runs only what is missing."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pandas as pd

EPISODE_KEY = ("method", "task", "episode")


def _default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(f"cannot serialise {type(o).__name__}")


def _plain(row: dict) -> dict:
    """A Parquet row as the journal wrote it: arrays as lists (missing values stay NaN or null)."""
    return {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in row.items()}


def _write_rows(path: Path, rows: list[dict]) -> None:
    """A journal file holding exactly `rows`, replaced atomically."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(json.dumps(r, default=_default) + "\n" for r in rows))
    os.replace(tmp, path)


def read_jsonl(path: Path) -> list[dict]:
    if not path.exists():
        return []
    rows = []
    with open(path) as f:
        for line in f:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:          # a line cut short by a crash: everything before it is intact
                break
    return rows


class Journal:
    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.ep_path, self.dec_path = self.folder / "episodes.jsonl", self.folder / "decodes.jsonl"
        if not self.ep_path.exists() and (self.folder / "episodes.parquet").exists():
            self._seed_from_parquet()      # a run as committed (journals are not): its rows, not a fresh start
        self.episodes = read_jsonl(self.ep_path)
        done = {tuple(r[k] for k in EPISODE_KEY) for r in self.episodes}
        self.decodes = [r for r in read_jsonl(self.dec_path) if tuple(r[k] for k in EPISODE_KEY) in done]
        self._rewrite_clean()

    def _rewrite_clean(self):
        """Rewrite the journals without torn lines or orphan decode rows, so appends start on a clean line."""
        for path, rows in ((self.ep_path, self.episodes), (self.dec_path, self.decodes)):
            if path.exists():
                _write_rows(path, rows)

    def _seed_from_parquet(self):
        """Journals from a finished compaction, so `--resume` on a clone (where *.jsonl is ignored by git) keeps the
        committed episodes and the compaction at its end does not overwrite them with the new ones alone."""
        for name, path in (("episodes.parquet", self.ep_path), ("decodes.parquet", self.dec_path)):
            src = self.folder / name
            _write_rows(path, [_plain(r) for r in pd.read_parquet(src).to_dict("records")] if src.exists() else [])

    def done(self) -> set[tuple]:
        return {tuple(r[k] for k in EPISODE_KEY) for r in self.episodes}

    def append(self, episode: dict, decodes: list[dict]) -> None:
        with open(self.dec_path, "a") as f:
            f.write("".join(json.dumps(r, default=_default) + "\n" for r in decodes))
            f.flush()
            os.fsync(f.fileno())
        with open(self.ep_path, "a") as f:
            f.write(json.dumps(episode, default=_default) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.episodes.append(episode)
        self.decodes.extend(decodes)

    def frames(self) -> tuple[pd.DataFrame, pd.DataFrame]:
        return pd.DataFrame(self.episodes), pd.DataFrame(self.decodes)

    def compact(self) -> None:
        eps, decs = self.frames()
        for df, name in ((eps, "episodes.parquet"), (decs, "decodes.parquet")):
            tmp = self.folder / (name + ".tmp")
            df.to_parquet(tmp, index=False)
            os.replace(tmp, self.folder / name)
