"""A method is a decoder with its options on a model (teacher, student or a checkpoint path).

`consistency` and `ceed` are names for the seed's rows, not new algorithms: Jacobi to convergence on the consistency-
distilled student, and early exit (sigma 16 by default; 8 is CEED-Turbo) on it. `early_exit` without --model uses
the student when the suite ships one (that is CEED) and the teacher otherwise; the model used is in every row.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from decoders import REGISTRY, get_decoder
from models.checkpoint import SHIPPED, checkpoint_path, shipped_path, suite_names

DIFFUSION = "diffusion"      # the checkpoint name of a suite's discrete-diffusion policy
# a suite's policies of FAST tokens (models/fast.py): the teacher, its CEED student, the student trained for one_forward
FAST_TEACHER, FAST_STUDENT, FAST_FUSED = "fast_teacher", "fast_student", "fast_student_fused"
ALIASES = {"consistency": ("jacobi", {}, "student"), "ceed": ("early_exit", {"sigma": 16}, "student")}


@dataclass(frozen=True)
class Method:
    decoder: str
    options: tuple = field(default=())          # sorted (key, value) pairs: hashable and stable
    model: str = "teacher"
    alias: str | None = None
    policy: str = "token"                       # token | expert | random (same interface, same runner)

    @property
    def label(self) -> str:
        if self.policy != "token":
            return self.policy
        name = self.alias or self.decoder
        # an alias hides its initial guess only at the defaults: ceed(init=prev) is another method than ceed
        opts = ",".join(f"{k}={v}" for k, v in self.options
                        if self.alias is None or (k, v) not in (("init", "random"), ("seed", 0)))
        return f"{name}({opts})@{Path(self.model).name if '/' in self.model else self.model}" if opts else \
            f"{name}@{Path(self.model).name if '/' in self.model else self.model}"

    @property
    def opts(self) -> dict:
        return dict(self.options)


def default_sigma(suite: str) -> int:
    """`ceed`'s exit point: the suite's measured choice (models/checkpoints/<suite>/names.json), else the seed's 16."""
    return int(suite_names(suite).get("ceed_sigma", 16))


def shipped_checkpoints() -> list[tuple[str, str, str]]:
    """-> (suite, name, one line from its training record) for every checkpoint under models/checkpoints, so that
    `--list` shows which named students exist and how each was made."""
    rows = []
    for ck in sorted(SHIPPED.glob("*/*/config.json")):
        rec = json.loads(ck.read_text()).get("record", {})
        kind = rec.get("kind", "?")
        words = [kind]
        if kind in ("teacher", "diffusion"):
            hyper = rec.get("hyper", {})
            words.append(f"behaviour cloning on {'+'.join(hyper.get('obs_keys', ['?']))}, {hyper.get('steps')} steps, "
                         f"{rec.get('n_demos')} demonstrations"
                         + (f", a transformers {hyper['arch']} LM" if hyper.get("arch") else "")
                         + (", FAST action tokens" if hyper.get("action_tokenizer") == "fast" else "")
                         + (f", its objects read from pixels by {Path(hyper['perceive']).name}"
                            if hyper.get("perceive") else ""))
        elif kind == "composed":            # models.compose (python -m training.perception compose)
            words.append(f"{Path(rec.get('policy', {}).get('path', '?')).name} with the perception stage "
                         f"{Path(rec.get('perception', {}).get('path', '?')).name} inside: reads pixels, not objects")
        elif kind == "student":
            was = Path(rec.get("teacher", "?")).name
            now = shipped_path(ck.parent.parent.name, was)
            words.append(f"of {now.name} (then named {was})" if now is not None and now.name != was else f"of {was}")
            if "alpha" in rec:          # training.interpolate
                words.append(f"interpolated {1 - rec['alpha']:g} {Path(rec['a']).name} + {rec['alpha']:g} "
                             f"{Path(rec['b']).name}")
            else:
                words.append(f"labels {rec.get('labels')}, w {rec.get('w')}, {rec.get('steps')} steps"
                             + (f" from {Path(rec['init']).name}" if rec.get("init") else "")
                             + (", with its own Jacobi states" if rec.get("student_states") else "")
                             + (f", {rec['fused_share']:g} of L_C's states one_forward's whole random guess"
                                if rec.get("fused_share") else ""))
            passes = rec.get("val_jacobi_passes")
            if passes:
                words.append(f"validation Jacobi passes {passes['teacher']:.2f} (teacher) -> {passes['student']:.2f}")
        rows.append((ck.parent.parent.name, ck.parent.name, ", ".join(words)))
    return rows


def has_student(suite: str, name: str = "student") -> bool:
    return (checkpoint_path(suite, name) / "config.json").is_file()


def student_teacher(suite: str, name: str = "student") -> str:
    """The model the suite's shipped student `name` was distilled from (its checkpoint record's `teacher`): a model
    name when that is a checkpoint shipped for the suite (teacher, teacher_state), else its path."""
    rec = json.loads((checkpoint_path(suite, name) / "config.json").read_text())["record"]
    p = Path(rec.get("teacher", "teacher"))
    if p.parent.name != suite:
        return str(p)
    shipped = shipped_path(suite, p.name)                   # a former name resolves too
    return shipped.name if shipped is not None else str(p)


def make_method(suite: str, decoder: str, options: dict | None = None, model: str | None = None) -> Method:
    options = dict(options or {})
    alias = None
    if decoder in ("expert", "random"):
        return Method(decoder, (), "-", None, policy=decoder)
    if decoder in ALIASES:
        alias, (decoder, preset, default_model) = decoder, ALIASES[decoder]
        if "sigma" in preset:
            preset = {**preset, "sigma": default_sigma(suite)}
        options = {**preset, **options}
        if model is None:
            if not has_student(suite):
                raise FileNotFoundError(f"{alias!r} needs the consistency-distilled student of suite {suite!r} "
                                        f"({checkpoint_path(suite, 'student')}); valid: a student there, trained "
                                        f"with `python -m training.distill --suite {suite}`, or {alias}@FOLDER")
            model = default_model
    elif decoder not in REGISTRY:
        raise KeyError(f"unknown decoder {decoder!r}; valid: {', '.join(sorted([*REGISTRY, *ALIASES]))}")
    if model is None and get_decoder(decoder).attention == "chunk":
        # a discrete-diffusion decoder decodes the suite's diffusion policy (a chunk-attention model), not the teacher
        if not has_student(suite, DIFFUSION):
            raise FileNotFoundError(f"decoder {decoder!r} needs a discrete-diffusion policy of suite {suite!r} "
                                    f"({checkpoint_path(suite, DIFFUSION)}); valid: one trained with `python -m "
                                    f"training.train --suite {suite} --objective mask`, or {decoder}@FOLDER")
        model = DIFFUSION
    if model is None:
        model = "student" if decoder == "early_exit" and has_student(suite) else "teacher"
    get_decoder(decoder).resolve(None, **options)        # fail fast on bad options, before any episode runs
    return Method(decoder, tuple(sorted(options.items())), model, alias)


_SPEC = re.compile(r"^(?P<dec>[a-z_]+)(?:\((?P<opts>[^)]*)\))?(?:@(?P<model>.+))?$")


def _value(v: str):
    if v.lower() in ("true", "false"):          # boolean options (token_reuse(exact=true)); labels print True
        return v.lower() == "true"
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return v


def parse_method(suite: str, spec: str) -> Method:
    """A method from the label the tables print, e.g. `ar@teacher`, `early_exit(sigma=8)@student`,
    `ceed(sigma=4)`, `jacobi(init=zeros)@runs/ablation/student_gt` (a checkpoint path): copy a row, rerun it."""
    m = _SPEC.match(spec.strip())
    if not m:
        raise ValueError(f"bad method {spec!r}; valid: decoder(option=value,...)@model, e.g. early_exit(sigma=8)@student")
    opts = {}
    for kv in filter(None, (m["opts"] or "").split(",")):
        if "=" not in kv:
            raise ValueError(f"bad option {kv!r} in method {spec!r}; valid: option=value")
        k, v = kv.split("=", 1)
        opts[k.strip()] = _value(v.strip())
    return make_method(suite, m["dec"], opts, m["model"])


def preset(name: str, suite: str, teacher: str | None = None) -> list[Method]:
    """bench: the comparison table (with a student: every exit point on teacher and student, the seed's Table 7; with
    the student trained for one_forward's fused pass, its row too: the README's headline methods are all in it);
    table7: only the exit-point grid. `teacher` swaps the teacher rows' model (bench: default `teacher`; table7:
    default the one the shipped student was distilled from). The student rows are added only beside the teacher the
    student was distilled from, so that every student row has its own teacher's AR row to compare with."""
    if name == "bench":
        teacher = teacher or "teacher"
        # the README's headline rows are all here: ar, jacobi(init=prev) (the best exact decoder), ceed(sigma=1) and
        # one_forward(sigma=1)@student_fused, so `make bench` reproduces that table on the user's machine
        ms = [make_method(suite, "ar", model=teacher), make_method(suite, "jacobi", model=teacher),
              make_method(suite, "jacobi", {"init": "prev"}, teacher)]
        # sigma 2 and 1 on the teacher too: the Table 7 grid stays complete beside CEED's 2 and 1 (our chunks
        # converge in <= 7 passes, so only exit points below 4 bind)
        ms += [make_method(suite, "early_exit", {"sigma": s}, teacher) for s in (16, 12, 8, 4, 2, 1)]
        ms.append(make_method(suite, "fastv", {"k": 2, "ratio": 0.5}, teacher))
        if has_student(suite) and teacher == student_teacher(suite):   # the student rows double as Table 7
            ms += [make_method(suite, "consistency")] + [make_method(suite, "ceed", {"sigma": s})
                                                         for s in (16, 12, 8, 4, 2, 1)]
        if has_student(suite, "student_fused") and teacher == student_teacher(suite, "student_fused"):
            ms.append(make_method(suite, "one_forward", {"sigma": 1}, "student_fused"))
        return ms
    if name == "frontier":
        return frontier_methods(suite, teacher or "teacher")
    if name == "fast":
        return fast_methods(suite, teacher or "teacher")
    if name == "table7":
        if not has_student(suite):
            raise FileNotFoundError(f"preset table7 needs the student of suite {suite!r}; valid: a suite that ships "
                                    "one, or --methods")
        teacher = teacher or student_teacher(suite)
        ms = []
        for model in (teacher, "student"):
            ms.append(make_method(suite, "jacobi", model=model))
            ms += [make_method(suite, "early_exit", {"sigma": s}, model) for s in (16, 12, 8, 4, 3, 2, 1)]
        return [make_method(suite, "ar", model=teacher)] + ms
    raise KeyError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")


PRESETS = ("bench", "fast", "frontier", "table7")


def fast_methods(suite: str, teacher: str) -> list[Method]:
    """fast: the decoders on FAST tokens beside the headline decoders on bins (the same episodes, paired). Bins: AR,
    Jacobi and speculative decoding from the previous chunk (the best exact decoders), CEED at sigma 1 and one_forward
    at sigma 1 on the student trained for its fused pass. FAST: AR; Jacobi from a random guess and from the previous
    chunk and speculative from the previous chunk (exact); early exit at sigma 1 on the teacher (one pass without
    consistency training); CEED at sigma 1, 2, 3 on the student; one_forward at sigma 1 and 2 on the student trained
    for its fused pass (the CEED student where the suite has none). bench.report.tokens sets them side by side."""
    if not has_student(suite, FAST_TEACHER):
        raise FileNotFoundError(f"preset fast needs the FAST teacher of suite {suite!r} "
                                f"({checkpoint_path(suite, FAST_TEACHER)}); valid: one trained with `python -m "
                                f"training.train --suite {suite} --action-tokenizer fast --out "
                                f"{checkpoint_path(suite, FAST_TEACHER)}`, or another preset")
    ms = [make_method(suite, "ar", model=teacher), make_method(suite, "jacobi", {"init": "prev"}, teacher),
          make_method(suite, "speculative", {"draft": "prev"}, teacher)]
    if has_student(suite) and student_teacher(suite) == teacher:
        ms.append(make_method(suite, "ceed", {"sigma": 1}))
    if has_student(suite, "student_fused") and student_teacher(suite, "student_fused") == teacher:
        ms.append(make_method(suite, "one_forward", {"sigma": 1}, "student_fused"))
    t = FAST_TEACHER
    ms += [make_method(suite, "ar", model=t), make_method(suite, "jacobi", model=t),
           make_method(suite, "jacobi", {"init": "prev"}, t), make_method(suite, "speculative", {"draft": "prev"}, t),
           make_method(suite, "early_exit", {"sigma": 1}, t)]
    if has_student(suite, FAST_STUDENT) and student_teacher(suite, FAST_STUDENT) == t:
        ms += [make_method(suite, "ceed", {"sigma": s}, FAST_STUDENT) for s in (1, 2, 3)]
    fused = FAST_FUSED if has_student(suite, FAST_FUSED) else FAST_STUDENT
    if has_student(suite, fused) and student_teacher(suite, fused) == t:
        ms += [make_method(suite, "one_forward", {"sigma": s}, fused) for s in (1, 2)]
    return ms


def frontier_methods(suite: str, teacher: str) -> list[Method]:
    """frontier: every decoder family beside AR on the same episodes, each at 1, 2 and 4 forward calls per chunk
    where it can be (bench.report.calls counts them), and the exact decoders at their best: AR; Jacobi and
    speculative decoding from the previous chunk (exact); speculative with the CEED student drafting; CEED at sigma
    1 and 3 (2 and 4 calls); one_forward on the fused student at sigma 1, 2, 4 (1, 2, 4 calls); and the discrete-
    diffusion policy: parallel (1 call), mask_predict at 2 and 4 steps, block_diffusion over blocks of 2 time steps
    in one call each (2 calls) and of 1 step (4 calls). A family whose checkpoint the suite lacks is left out."""
    ms = [make_method(suite, "ar", model=teacher), make_method(suite, "jacobi", {"init": "prev"}, teacher),
          make_method(suite, "speculative", {"draft": "prev"}, teacher)]
    if has_student(suite) and teacher == student_teacher(suite):
        ms += [make_method(suite, "speculative", {"draft": "student"}, teacher),
               make_method(suite, "ceed", {"sigma": 1}), make_method(suite, "ceed", {"sigma": 3})]
    if has_student(suite, "student_fused") and teacher == student_teacher(suite, "student_fused"):
        ms += [make_method(suite, "one_forward", {"sigma": s}, "student_fused") for s in (1, 2, 4)]
    if has_student(suite, DIFFUSION):
        ms += [make_method(suite, "parallel", model=DIFFUSION),
               *[make_method(suite, "mask_predict", {"steps": k}, DIFFUSION) for k in (2, 4)],
               make_method(suite, "block_diffusion", {"block": 2, "steps": 1}, DIFFUSION),
               make_method(suite, "block_diffusion", {"block": 1, "steps": 1}, DIFFUSION)]
    return ms
