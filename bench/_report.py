"""What the benchmarks share: print the JSON report and write it to --out; /proc readings."""

from __future__ import annotations

import json
import os
from pathlib import Path

__all__ = ['emit', 'proc_table', 'children', 'proc_stat']

CLK_TCK = os.sysconf('SC_CLK_TCK')


def emit(report: dict, out: str | Path) -> None:
    """Print ``report`` as JSON on stdout and write the same text to ``out``."""
    text = json.dumps(report, indent=2)
    print(text)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text + '\n')


def proc_table() -> dict[int, int]:
    """pid -> ppid of every process."""
    out = {}
    for d in os.listdir('/proc'):
        if not d.isdigit():
            continue
        try:
            with open(f'/proc/{d}/stat') as f:
                s = f.read()
        except OSError:
            continue
        out[int(d)] = int(s[s.rindex(')') + 2:].split()[1])
    return out


def children(pid: int) -> list[int]:
    """The pids whose parent is ``pid``."""
    return [p for p, parent in proc_table().items() if parent == pid]


def proc_stat(pid: int) -> tuple[float, float, float] | None:
    """(utime + stime s, VmRSS MiB, VmHWM MiB) of a live process, None when gone."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            s = f.read()
        with open(f'/proc/{pid}/status') as f:
            status = f.read()
    except OSError:
        return None
    rest = s[s.rindex(')') + 2:].split()
    mem = {line.split(':')[0]: int(line.split()[1]) / 1024 for line in status.splitlines()
           if line.startswith(('VmRSS:', 'VmHWM:'))}
    return (int(rest[11]) + int(rest[12])) / CLK_TCK, mem.get('VmRSS', 0.0), \
        mem.get('VmHWM', 0.0)
