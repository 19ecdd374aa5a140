"""What the benchmarks share: print the JSON report and write it to --out."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ['emit']


def emit(report: dict, out: str | Path) -> None:
    """Print ``report`` as JSON on stdout and write the same text to ``out``."""
    text = json.dumps(report, indent=2)
    print(text)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text + '\n')
