"""Where the checkout's own folders are, for the modules that read files shipped beside the code."""
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]      # the checkout: common/ is one level below it
DOCS = ROOT / "docs"
