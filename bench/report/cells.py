"""One table cell formatter for every report table (summary, ceiling, Table 7 layout): a missing value is blank."""
from __future__ import annotations

import math


def missing(v) -> bool:
    """None, NaN or inf: a value the run did not measure or that does not apply (a speedup without an AR row,
    one_forward's decode-only columns, tok/s of a policy that emits no tokens)."""
    return v is None or (isinstance(v, (float, int)) and not isinstance(v, bool) and not math.isfinite(v))


def cell(v, spec: str = ".1f", unit: str = "") -> str:
    """`v` formatted with its unit ("x", "%"), or blank: a blank says "does not apply", never "-x" or "nanx"."""
    return "" if missing(v) else format(v, spec) + unit
