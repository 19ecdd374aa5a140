"""Static checks inside make test: ruff (99 columns, pyflakes and pycodestyle), mypy (the whole
package, stricter on core/, configured in setup.cfg) and no function over 80 lines."""

from __future__ import annotations

import ast
from pathlib import Path
import subprocess

from conftest import REPO, VENV_BIN

MAX_FUNCTION_LINES = 80


def test_ruff_finds_nothing():
    proc = subprocess.run([str(VENV_BIN / 'ruff'), 'check', '--no-cache', 'lb_consensus', 'test',
                           'bench', 'scripts', 'launch'], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-1000:]


def test_mypy_finds_nothing():
    proc = subprocess.run([str(VENV_BIN / 'mypy'), '--no-incremental', 'lb_consensus'],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-1000:]


def long_functions(root: Path, limit: int) -> list[str]:
    """'path:line name (N lines)' for every function or method of more than limit lines."""
    found = []
    for path in sorted(root.rglob('*.py')):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > limit:
                    found.append(f'{path.relative_to(root.parent)}:{node.lineno} {node.name} '
                                 f'({lines} lines)')
    return found


def test_no_function_is_longer_than_80_lines():
    assert long_functions(REPO / 'lb_consensus', MAX_FUNCTION_LINES) == []


def test_the_length_check_sees_a_long_function(tmp_path):
    pkg = tmp_path / 'pkg'
    pkg.mkdir()
    body = ''.join(f'    x{i} = {i}\n' for i in range(MAX_FUNCTION_LINES))
    (pkg / 'm.py').write_text(f'def short():\n    return 1\n\n\ndef long():\n{body}')
    assert long_functions(pkg, MAX_FUNCTION_LINES) == ['pkg/m.py:5 long (81 lines)']
