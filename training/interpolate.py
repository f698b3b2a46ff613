"""Weight interpolation between two students of one teacher (not the seed's; WiSE-FT / model-soup style).

    python -m training.interpolate --suite metaworld --a student_onpolicy --b student_states --alpha 0.3 \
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
import sys
from pathlib import Path

from common.cli import Parser, Refused, command, number_in, output_path, refusing
from common.provenance import git_revision
from models.checkpoint import checkpoint_path, load_checkpoint, recorded_path, save_checkpoint
from training.checks import known_suite
from training.distill import require_same_shape, today_folder


def check_interpolate(a_path: Path, b_path: Path, alpha: float, out: Path, suite: str | None = None):
    """Everything checked before the mix is computed or written: -> both loaded checkpoints and the teacher."""
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"--alpha {alpha}: out of range; valid values lie in [0, 1] (0 gives A, 1 gives B)")
    output_path("--out", out)
    for flag, p in (("--a", a_path), ("--b", b_path)):
        if out.resolve() == Path(p).resolve():
            raise Refused(f"--out {out} is {flag}", "a folder other than the two inputs")
    with refusing("--a: "):
        a = load_checkpoint(a_path, suite=suite)
    with refusing("--b: "):
        b = load_checkpoint(b_path, suite=suite)
    require_same_shape(f"--b {b_path}", b[0], b[1], a[0], a[1], a_path, valid="a student of --a's teacher")
    teachers = {str(p): c.get("record", {}).get("teacher") for p, c in ((a_path, a[3]), (b_path, b[3]))}
    # one teacher however each record names it (a former name of a shipped teacher is the same teacher)
    if None in teachers.values() or len({today_folder(t) for t in teachers.values()}) != 1:
        raise ValueError(f"--a and --b must be students of one teacher (their records name {teachers}); valid: two "
                         "checkpoints written by `python -m training.distill` from the same --teacher")
    return a, b, teachers[str(a_path)]


def interpolate(a_path: Path, b_path: Path, alpha: float, out: Path, checked=None) -> dict:
    """`checked`: what check_interpolate returned for these arguments (else it is called here)."""
    (a, atok, itok, acfg), (b, _, _, bcfg), teacher = checked or check_interpolate(a_path, b_path, alpha, out)
    sa, sb = a.state_dict(), b.state_dict()
    mixed = {k: (1.0 - alpha) * sa[k].float() + alpha * sb[k].float() for k in sa}
    a.load_state_dict(mixed)
    keep = ("w", "steps", "labels", "init", "val_jacobi_passes", "git_rev")
    record = {"kind": "student", "objective": "weight interpolation (1 - alpha) A + alpha B of two students",
              "teacher": teacher, "alpha": alpha, "a": recorded_path(a_path), "b": recorded_path(b_path),
              "a_record": {k: acfg["record"].get(k) for k in keep},
              "b_record": {k: bcfg["record"].get(k) for k in keep}, "git_rev": git_revision()}
    save_checkpoint(out, a, atok, itok, record)
    return record


@command
def main(argv=None):
    ap = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", required=True)
    ap.add_argument("--a", required=True, help="student at alpha = 0 (a folder or a name shipped for the suite)")
    ap.add_argument("--b", required=True, help="student at alpha = 1")
    ap.add_argument("--alpha", type=number_in(0, 1, note=" (0 gives A, 1 gives B)"), required=True,
                    help="share of B, in [0, 1]")
    ap.add_argument("--out", required=True, help="checkpoint folder to write")
    a = ap.parse_args(argv)
    known_suite(a.suite)
    paths = checkpoint_path(a.suite, a.a), checkpoint_path(a.suite, a.b), a.alpha, Path(a.out)
    with refusing():            # CheckpointError is a ValueError too
        checked = check_interpolate(*paths, suite=a.suite)
    rec = interpolate(*paths, checked=checked)
    print(json.dumps({k: rec[k] for k in ("a", "b", "alpha")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
