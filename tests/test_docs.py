"""The docs show real code and the tables' definitions come from one page, so neither can drift."""
import itertools
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_adding_a_decoder_shows_the_real_file():
    doc = (ROOT / "docs" / "adding-a-decoder.md").read_text()
    code = (ROOT / "decoders" / "jacobi_commit.py").read_text().rstrip()
    assert f"```python\n{code}\n```" in doc
    assert "jacobi_commit" in (ROOT / "decoders" / "__init__.py").read_text()
    assert len(code.splitlines()) < 50


def test_summary_definitions_are_metrics_md_verbatim():
    from bench.report.summary import DEFINITIONS
    doc = (ROOT / "docs" / "metrics.md").read_text()
    body = DEFINITIONS.split("\n", 1)[1]
    assert body in doc and body.count("\n- ") >= 8           # the whole list, not a fragment


# --- paths named in the docs -------------------------------------------------------------------------------------
# A path is checked when it starts with one of the checkout's own folders; runs/, data/ and .venv/ are made at run
# time and not checked. `scripts/` was retired (issue 44: experiments/ and experiments/probes/): a path in it is dead.
PROJECT_FOLDERS = (".ci", "bench", "common", "decoders", "docs", "experiments", "models", "results", "suites",
                   "tests", "training")
RETIRED_FOLDERS = ("scripts",)
_ROOTS = "|".join(re.escape(f) for f in PROJECT_FOLDERS + RETIRED_FOLDERS)
PATH_TOKEN = re.compile(rf"(?<![\w./-])(?:{_ROOTS})/[\w./-]*")
PLACEHOLDER = "<{*$["                 # `models/checkpoints/<suite>/`, `results/*/bench`: only the part before counts
LINK = re.compile(r"\]\(([^)\s#]+)(?:#[^)]*)?\)")
MODULE = re.compile(r"python -m (\w+(?:\.\w+)*)")
PACKAGES = ("bench", "common", "decoders", "experiments", "models", "suites", "training")
RESTORE = re.compile(r"git checkout \S+ -- (.*)")      # a restore command names paths that exist after it runs


def doc_files() -> list[Path]:
    """README.md, docs/**/*.md and results/README.md (results/archive/ keeps the text of its time, unchecked)."""
    return [ROOT / "README.md", ROOT / "results" / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def path_tokens(text: str) -> list[str]:
    """Every `dir/...` path in a text that starts with a project folder, cut before a placeholder or a glob."""
    out = []
    for m in PATH_TOKEN.finditer(text):
        token = m.group(0)
        if m.end() < len(text) and text[m.end()] in PLACEHOLDER:
            token = token[:token.rfind("/") + 1]
        out.append(token.rstrip(".,;:"))
    return out


def restorable(texts: list[str]) -> set[str]:
    """Paths that a `git checkout REV -- PATH ...` line in the docs restores (removed checkpoints, results)."""
    return {p.rstrip("/`") for t in texts for line in RESTORE.findall(t) for p in path_tokens(line)}


def dead_paths(path: Path, text: str, restore: set[str]) -> list[str]:
    """The repository paths a doc names that are not in the checkout: `dir/file`, `dir/`, links, `python -m` modules.
    results/README.md also names its folders relative to results/ (`metaworld/table7/`)."""
    dead = []
    for line in text.splitlines():
        tokens = [] if RESTORE.search(line) else path_tokens(line)
        dead += [t for t in tokens if t.split("/")[0] in RETIRED_FOLDERS
                 or not ((ROOT / t).exists() or t.rstrip("/") in restore
                         or any(t.startswith(r + "/") for r in restore))]
    if path == ROOT / "results" / "README.md":
        dead += [f"results/{t}" for t in results_tokens(text) if not (ROOT / "results" / t).exists()]
    for target in LINK.findall(text):
        if "://" in target or target.startswith("mailto:"):
            continue
        resolved = (path.parent / target).resolve()
        if resolved.is_relative_to(ROOT) and not resolved.exists():
            dead.append(target)
    for module in MODULE.findall(text):
        parts = module.rstrip(".").split(".")
        named = list(itertools.takewhile(lambda part: not part.isupper(), parts))   # `experiments.probes.NAME`
        base = ROOT.joinpath(*named)
        found = base.is_dir() if len(named) < len(parts) else (base.with_suffix(".py").exists()
                                                               or (base / "__init__.py").exists())
        if parts[0] in PACKAGES and not found:
            dead.append(f"python -m {module}")
    return dead


def results_tokens(text: str, under: Path = ROOT / "results") -> list[str]:
    """Paths relative to a results folder (`metaworld/table7/`, `libero_long/bench.json`) named in its README."""
    subdirs = sorted(p.name for p in under.iterdir() if p.is_dir() and p.name != "archive")
    pattern = re.compile(rf"(?<![\w./-])(?:{'|'.join(map(re.escape, subdirs))})/[\w./-]*")
    return [m.group(0).rstrip(".,;:") for m in pattern.finditer(text)]


def test_docs_name_no_dead_paths():
    texts = {p: p.read_text() for p in doc_files()}
    restore = restorable(list(texts.values()))
    dead = {str(p.relative_to(ROOT)): d for p, t in texts.items() if (d := dead_paths(p, t, restore))}
    assert not dead, f"paths named in the docs that the checkout does not have: {dead}"


def test_dead_path_rule_finds_dead_paths(tmp_path):
    """The rule above on made-up text: it must see a dead file, folder, link and module, and pass live ones."""
    doc = ROOT / "docs" / "x.md"
    text = ("`models/transformer.py`, models/checkpoints/<suite>/names.json, `results/*/bench`, runs/x/, `.venv/`\n"
            "`models/no_such_file.py`, see bench/nowhere/ and scripts/pixels.sh; [a](../README.md) [b](gone.md)\n"
            "python -m bench.run, python -m bench.no_such_tool, python -m pytest, python -m experiments.probes.NAME\n"
            "python -m bench.nowhere.NAME\n"
            "git checkout abba21c -- models/checkpoints/libero_long/removed_one\n"
            "`models/checkpoints/libero_long/removed_one/config.json`\n")
    restore = restorable([text])
    assert dead_paths(doc, text, restore) == ["models/no_such_file.py", "bench/nowhere/", "scripts/pixels.sh",
                                              "gone.md", "python -m bench.no_such_tool",
                                              "python -m bench.nowhere.NAME"]


def run_folders(under: Path) -> list[str]:
    """Folders below `under` that hold a run (episodes.parquet), relative to it."""
    return sorted(str(p.parent.relative_to(under)) for p in under.rglob("episodes.parquet"))


def test_results_readme_names_every_live_result():
    """Every run folder outside results/archive/ is named in results/README.md, and every markdown table there is
    named itself or through a folder above it."""
    results = ROOT / "results"
    named = {t.rstrip("/") for t in results_tokens((results / "README.md").read_text())}
    runs = [r for r in run_folders(results) if not r.startswith("archive/")]
    tables = [str(p.relative_to(results)) for p in results.rglob("*.md")
              if p.parts[len(results.parts)] != "archive" and p != results / "README.md"]
    missing = [r for r in runs if r not in named]
    missing += [t for t in tables if not any(t == n or t.startswith(n + "/") for n in named)]
    assert len(runs) >= 30 and not missing, f"results not named in results/README.md: {missing}"


def test_archive_readme_names_every_archived_result():
    """results/archive/<suite>/ holds superseded runs; its README has one line for each, and names none it lacks."""
    archive = ROOT / "results" / "archive"
    entries = {str(p.relative_to(archive)) for suite in archive.iterdir() if suite.is_dir() for p in suite.iterdir()}
    named = {t.rstrip("/") for t in results_tokens((archive / "README.md").read_text(), archive)}
    assert entries and entries == named, (f"archived, no line: {sorted(entries - named)}; "
                                          f"a line, not archived: {sorted(named - entries)}")
