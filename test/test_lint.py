"""The linter (ruff at 99 columns, pyflakes and pycodestyle) finds nothing.

mypy is pinned too and configured in setup.cfg; with check_untyped_defs it still reports
142 errors (numpy unions, dict-shaped results), so it is not part of make test yet.
"""

from __future__ import annotations

import subprocess

from conftest import REPO, VENV_BIN


def test_ruff_finds_nothing():
    proc = subprocess.run([str(VENV_BIN / 'ruff'), 'check', '--no-cache', 'lb_consensus', 'test',
                           'bench', 'scripts'], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-1000:]

