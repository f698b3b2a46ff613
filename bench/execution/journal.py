"""Crash-safe results: rows are appended to JSON-lines journals as each episode finishes (decode rows first, then
the episode row, so an episode counts as done only when all its rows are on disk), and compacted into Parquet
files with atomic renames. An interrupted or crashed run keeps every finished episode; `--resume` reads the
journal, drops the rows of episodes that never finished, and runs only what is missing.

What reading a journal survives (tests/bench/test_faults.py):
- a torn last line (the driver killed mid-write): dropped silently; its episode had not finished;
- a damaged line anywhere else (a disk or an editor): a warning names the file and the line, the line is kept
  verbatim in `<journal>.damaged`, and the episode it belonged to runs again. An episode row records how many decode
  rows it has (`decode_rows`), which is how a lost decode line is found;
- a full disk while appending (ENOSPC): both journals are cut back to the last whole episode before the error goes
  on, so the journal ends on whole episodes whatever was half written.

One run at a time writes a folder: `hold_run_folder` takes an flock on `run.lock` there (the kernel drops it when
its holder dies, however it dies) and refuses a second run in one line.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import signal
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd

from common.cli import Refused
from common.files import atomic_path

EPISODE_KEY = ("method", "task", "episode")
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)
LOCK_NAME = "run.lock"


def _default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"cannot serialise {type(o).__name__}")


def _line(row: dict) -> bytes:
    return (json.dumps(row, default=_default) + "\n").encode()


def _plain(row: dict) -> dict:
    """A Parquet row as the journal wrote it: arrays as lists (missing values stay NaN or null)."""
    return {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in row.items()}


def _key(row: dict) -> tuple:
    return tuple(row[k] for k in EPISODE_KEY)


def _write_rows(path: Path, rows: list[dict]) -> None:
    """A journal file holding exactly `rows`, replaced atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(b"".join(_line(r) for r in rows))


def read_jsonl(path: Path) -> tuple[list[dict], list[tuple[int, bytes, str]]]:
    """-> (rows, damaged lines as (line number, the line's bytes, why)). A last line that does not parse and has no
    newline is a write cut short (a kill, a full disk): dropped silently, everything before it is intact."""
    if not path.exists():
        return [], []
    lines = path.read_bytes().split(b"\n")
    torn_last = lines[-1] != b""                # the file did not end on a newline
    if not torn_last:
        lines.pop()
    rows, damaged = [], []
    for i, raw in enumerate(lines):
        try:
            row = json.loads(raw)
            _key(row)                           # a row without its episode key is no row
            rows.append(row)
        except (ValueError, TypeError, KeyError) as e:    # JSONDecodeError and UnicodeDecodeError are ValueErrors
            if not (torn_last and i == len(lines) - 1):
                damaged.append((i + 1, raw, f"{type(e).__name__}: {e}"[:80]))
    return rows, damaged


def _damage(path: Path, damaged: list) -> None:
    """Keep the damaged lines verbatim beside the journal (appended: an earlier repair's are kept too) and say so."""
    if not damaged:
        return
    keep = path.with_name(path.name + ".damaged")
    with open(keep, "ab") as f:
        f.write(b"".join(raw + b"\n" for _, raw, _ in damaged))
    for n, _, why in damaged:
        print(f"warning: {path} line {n} is damaged ({why}); kept in {keep}, its episode runs again",
              file=sys.stderr)


def _decode_rows(ep: dict) -> int | None:
    """The decode rows an episode row says it has; None for rows written before episodes recorded it."""
    n = ep.get("decode_rows")
    return None if n is None or (isinstance(n, float) and np.isnan(n)) else int(n)


class Journal:
    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.ep_path, self.dec_path = self.folder / "episodes.jsonl", self.folder / "decodes.jsonl"
        if not self.ep_path.exists() and (self.folder / "episodes.parquet").exists():
            self._seed_from_parquet()      # a run as committed (journals are not): its rows, not a fresh start
        episodes, bad_ep = read_jsonl(self.ep_path)
        decodes, bad_dec = read_jsonl(self.dec_path)
        _damage(self.ep_path, bad_ep)
        _damage(self.dec_path, bad_dec)
        # an episode is whole when its row is there once and its decode rows are all there (a damaged or lost decode
        # line leaves one short): only whole episodes are kept, the others run again
        count = Counter(_key(r) for r in decodes)
        seen: set[tuple] = set()
        self.episodes = []
        for r in episodes:
            k, n = _key(r), _decode_rows(r)
            if k not in seen and (n is None or count[k] == n):
                seen.add(k)
                self.episodes.append(r)
        rerun = {_key(r) for r in episodes} - seen
        if rerun:
            print(f"warning: {len(rerun)} journalled episode(s) in {self.folder} are missing rows and run again: "
                  + ", ".join("/".join(map(str, k)) for k in sorted(rerun, key=str)), file=sys.stderr)
        self.decodes = [r for r in decodes if _key(r) in seen]
        self._rewrite_clean()
        self._sizes = {p: p.stat().st_size if p.exists() else 0 for p in (self.ep_path, self.dec_path)}

    def _rewrite_clean(self):
        """Rewrite the journals without torn or damaged lines or orphan decode rows, so appends start on a clean
        line."""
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
        return {_key(r) for r in self.episodes}

    def append(self, episode: dict, decodes: list[dict]) -> None:
        """Both rows on disk (fsynced), or neither: on any error (ENOSPC) the journals are cut back to the sizes they
        had after the last whole episode, which needs no space, and the error goes on to the driver."""
        try:
            self._write(self.dec_path, b"".join(_line(r) for r in decodes))
            self._write(self.ep_path, _line(episode))
        except OSError:
            for path, size in self._sizes.items():
                if path.exists():
                    os.truncate(path, size)
            raise
        self._sizes = {p: p.stat().st_size for p in (self.ep_path, self.dec_path)}
        self.episodes.append(episode)
        self.decodes.extend(decodes)

    @staticmethod
    def _write(path: Path, data: bytes) -> None:
        """Append all of `data` and fsync (unbuffered: a short write is written on, and a full disk raises here)."""
        with open(path, "ab", buffering=0) as f:
            view = memoryview(data)
            while view:
                view = view[f.write(view):]
            os.fsync(f.fileno())

    def frames(self) -> tuple[pd.DataFrame, pd.DataFrame]:
        return pd.DataFrame(self.episodes), pd.DataFrame(self.decodes)

    def compact(self) -> None:
        """Both Parquet files written beside their targets first (a full disk leaves the old pair as it was), then
        each renamed into place; the journal stays the truth for `--resume` either way."""
        eps, decs = self.frames()
        with atomic_path(self.folder / "decodes.parquet") as dec_tmp:
            with atomic_path(self.folder / "episodes.parquet") as ep_tmp:
                eps.to_parquet(ep_tmp, index=False)
                decs.to_parquet(dec_tmp, index=False)
            _kill_for_test("compaction")       # episodes.parquet replaced, decodes.parquet not yet
        # (the outer block's exit renames decodes.parquet into place)


def _kill_for_test(point: str) -> None:
    """Tests only (tests/bench/test_faults.py): VLA_TEST_KILL=POINT SIGKILLs the driver there, as a machine that
    kills it would (no handler, no cleanup runs)."""
    if os.environ.get("VLA_TEST_KILL") == point:
        os.kill(os.getpid(), signal.SIGKILL)


def is_disk_full(e: BaseException) -> bool:
    return isinstance(e, OSError) and e.errno in DISK_FULL


class RunLock:
    """An exclusive flock on `run.lock` in a run folder, holding its holder's pid and start time for the refusal
    message. The kernel releases it when the holder's process ends, even by SIGKILL; `release` also removes the
    file after a clean end, so a finished run folder holds no lock file."""

    def __init__(self, folder: Path):
        self.path = Path(folder) / LOCK_NAME
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)     # not inherited by worker processes
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 200).decode(errors="replace").strip() or "pid unknown"
                os.close(fd)
                raise Refused(f"--out {folder} is in use by another run ({holder})",
                              "wait until that run ends, or another --out") from None
            # the file may have been removed by a holder's release between our open and our lock: lock the file
            # that is there now, or two runs could each hold a lock on a different file
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        self.fd = fd
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"pid {os.getpid()}, started {time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode())
        except OSError:           # a full disk: the lock holds without its note
            pass

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self.fd)                  # closing drops the flock
            self.fd = None


def hold_run_folder(folder: Path) -> RunLock:
    return RunLock(folder)
