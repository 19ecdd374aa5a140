"""lb-param (being written)."""

from __future__ import annotations

import sys

__all__ = ['main']


def main(argv: list[str] | None = None) -> int:
    print('lb-param: not yet', file=sys.stderr)
    return 1
