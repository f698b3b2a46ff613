"""Writes that a crash, a kill or a full disk never leave half done: write beside the target, then one rename; and a
folder's content hash (what a run records of each checkpoint it uses)."""
from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path` to write to; on a clean exit it replaces `path` in one `os.replace`
    (atomic on one filesystem), so readers see the old file or the new one, never a part. On an exception (ENOSPC,
    an interrupt) the temporary file is removed and `path` is left as it was."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def folder_sha256(folder: str | Path) -> str:
    """One sha256 over every file under `folder` (their paths relative to it, sorted, and their bytes): changes when
    any file is edited, added, removed or renamed. A checkpoint's identity for a run (bench.run records it)."""
    folder = Path(folder)
    h = hashlib.sha256()
    for p in sorted(q for q in folder.rglob("*") if q.is_file()):
        h.update(p.relative_to(folder).as_posix().encode() + b"\0")
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        h.update(b"\0")
    return h.hexdigest()
