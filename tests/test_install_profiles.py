"""The bare install profile, `pip install -e '.[test]'` (no `hf`, no `ray` extra), inside any environment: pytest
reruns in a child process with VLA_WITHOUT=transformers,ray (tests/conftest.py makes those imports fail), over every
test module that touches an extra. It must pass, every skip must say which extra is missing (or be about CUDA, which
no extra installs), and the whole suite must still collect that way. The four real profiles in their own venvs are
the lead's check (docs/reproduce.md); this is the one CI can run."""
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import EXTRAS

ROOT = Path(__file__).resolve().parents[1]
TOUCHES_AN_EXTRA = re.compile(r"\b(transformers|ray)\b|importorskip_extra|models\.hf|random_hf_model")
SKIPPED = re.compile(r"^SKIPPED \[(\d+)\] (\S+?):\d+: (.*)$", re.M)


def modules_touching_an_extra() -> list[str]:
    """Test modules whose text names an extra's package or the helpers around one (found, not listed, so that a new
    module is covered the day it is added)."""
    return sorted(str(p.relative_to(ROOT)) for p in (ROOT / "tests").rglob("test_*.py")
                  if p.name != Path(__file__).name and TOUCHES_AN_EXTRA.search(p.read_text()))


def bare_pytest(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST_", "VLA_WITHOUT"))}   # no xdist worker's
    env["VLA_WITHOUT"] = ",".join(EXTRAS)
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o", "addopts=", *args],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


def test_the_switch_finds_the_modules_that_touch_an_extra():
    found = modules_touching_an_extra()
    for module in ("tests/models/test_hf.py", "tests/bench/test_batched.py", "tests/bench/test_hf_pipeline.py",
                   "tests/bench/test_executors.py"):
        assert module in found, found


@pytest.mark.slow
def test_without_the_extras_the_suite_passes_and_every_skip_names_the_missing_extra():
    proc = bare_pytest("-rs", *modules_touching_an_extra())
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    # (the switch's own note, "(VLA_WITHOUT=ray,transformers)", names both packages: it does not count)
    skips = [(int(n), where, re.sub(r" \(VLA_WITHOUT=[^)]*\)", "", reason))
             for n, where, reason in SKIPPED.findall(proc.stdout)]
    assert skips, out[-4000:]
    names = {pkg: (pkg, f"[{extra}]") for pkg, extra in EXTRAS.items()}
    for n, where, reason in skips:
        assert any(w in reason for ws in names.values() for w in ws) or "CUDA" in reason, (where, reason)
    # each extra's tests did skip (the switch took effect for both), and the transformers skips say how to install
    for pkg, words in names.items():
        assert any(any(w in reason for w in words) for _, _, reason in skips), (pkg, skips)
    assert all("pip install -e '.[hf]'" in r for _, _, r in skips if "transformers" in r), skips
    assert sum(n for n, _, _ in skips) >= 20, skips           # the HF rows of test_batched too, not only modules
    assert re.search(r"\d+ passed", proc.stdout), proc.stdout[-2000:]


@pytest.mark.slow
def test_without_the_extras_the_whole_suite_collects():
    proc = bare_pytest("--collect-only", "tests")
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    assert re.search(r"^\d+ tests? collected in ", proc.stdout, re.M), out[-2000:]     # no ", N errors"
