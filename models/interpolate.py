"""Weight interpolation between two students of one teacher (not the seed's; WiSE-FT / model-soup style).

    python -m models.interpolate --suite metaworld --a student_onpolicy --b student_states --alpha 0.3 \
        --out models/checkpoints/metaworld/student_interp      # the committed Meta-World student_interp

writes a checkpoint whose every tensor is (1 - alpha) * A + alpha * B. Why: a consistency continuation (B, started
from A with `--init`) moves along one line from "more AR-faithful, more iterations" (A) to "fewer iterations, a little
less success" (B); the points between are reachable without another training, and one closed-loop evaluation each
says where on that line the suite's bar lies. Only checkpoints of the same shape and tokenizer that descend from the
same teacher are accepted (they share the initialisation, so their weights are linearly connected; unrelated models
averaged this way give noise).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from .checkpoint import load_checkpoint, save_checkpoint
from .distill import require_same_shape, teacher_folder
from .train import git_rev


def interpolate(a_path: Path, b_path: Path, alpha: float, out: Path) -> dict:
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"--alpha {alpha}: valid values lie in [0, 1] (0 gives A, 1 gives B)")
    a, atok, itok, acfg = load_checkpoint(a_path)
    b, btok, _, bcfg = load_checkpoint(b_path)
    require_same_shape(f"--b {b_path}", b, btok, a, atok, a_path, valid="a student of --a's teacher")
    teachers = {str(p): c.get("record", {}).get("teacher") for p, c in ((a_path, acfg), (b_path, bcfg))}
    if None in teachers.values() or len(set(teachers.values())) != 1:
        raise ValueError(f"--a and --b must be students of one teacher (their records name {teachers}); valid: two "
                         "checkpoints written by `python -m models.distill` from the same --teacher")
    sa, sb = a.state_dict(), b.state_dict()
    mixed = {k: (1.0 - alpha) * sa[k].float() + alpha * sb[k].float() for k in sa}
    a.load_state_dict(mixed)
    keep = ("w", "steps", "labels", "init", "val_jacobi_passes", "git_rev")
    record = {"kind": "student", "objective": "weight interpolation (1 - alpha) A + alpha B of two students",
              "teacher": teachers[str(a_path)], "alpha": alpha, "a": str(a_path), "b": str(b_path),
              "a_record": {k: acfg["record"].get(k) for k in keep},
              "b_record": {k: bcfg["record"].get(k) for k in keep}, "git_rev": git_rev()}
    save_checkpoint(out, a, atok, itok, record)
    return record


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", required=True)
    ap.add_argument("--a", required=True, help="student at alpha = 0 (a folder or a name shipped for the suite)")
    ap.add_argument("--b", required=True, help="student at alpha = 1")
    ap.add_argument("--alpha", type=float, required=True, help="share of B, in [0, 1]")
    ap.add_argument("--out", required=True, help="checkpoint folder to write")
    a = ap.parse_args(argv)
    try:
        rec = interpolate(teacher_folder(a.suite, a.a), teacher_folder(a.suite, a.b), a.alpha, Path(a.out))
    except ValueError as e:    # CheckpointError is a ValueError too
        raise SystemExit(f"error: {e}") from None
    print(json.dumps({k: rec[k] for k in ("a", "b", "alpha")}))


if __name__ == "__main__":
    main()
