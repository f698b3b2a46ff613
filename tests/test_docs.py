"""The docs show real code and the tables' definitions come from one page, so neither can drift."""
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
