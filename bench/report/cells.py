"""One table cell formatter for every report table (summary, ceiling, Table 7 layout): a missing value is blank."""
from __future__ import annotations

import math

import pandas as pd


def missing(v) -> bool:
    """None, NaN or inf: a value the run did not measure or that does not apply (a speedup without an AR row,
    one_forward's decode-only columns, tok/s of a policy that emits no tokens)."""
    if v is None or pd.isna(v):
        return True
    try:
        return not math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def cell(v, spec: str = ".1f", unit: str = "") -> str:
    """`v` formatted with its unit ("x", "%"), or blank: a blank says "does not apply", never "-x" or "nanx"."""
    return "" if missing(v) else format(v, spec) + unit
