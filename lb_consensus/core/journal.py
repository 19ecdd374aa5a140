"""A durable journal of one node's state: sqlite, one fsync'd commit per tick boundary.

The LoadAgent writes ``AgentCore.snapshot()`` here at every tick boundary *before* it
publishes what the tick produced (transfers, acknowledgements, completions). So whatever
another agent has seen from this one is in the journal, and an agent killed with SIGKILL
and restarted from it applies nothing twice and loses nothing: transfers it had sent are
pending again and are resent (the receivers apply each id once), transfers it had applied
but not acknowledged are not in the journal, so their senders resend them. The tick's
completions also go into the snapshot (``outbox``): a restarted agent reports them again,
in case it died between the commit and the JobsCompleted (one report per agent and tick).
"""

from __future__ import annotations

import json
from pathlib import Path
import sqlite3
from typing import Any

__all__ = ['Journal', 'JournalError']


class JournalError(RuntimeError):
    """The journal cannot be opened or read (the message names the file)."""


class Journal:
    """The newest committed snapshot of one node (older ones are replaced).

    ``name``: an agent id (the file is ``agent_<id>.sqlite``) or a node name (the job
    source journals as ``job_source.sqlite``).
    """

    def __init__(self, directory: str | Path, name: int | str) -> None:
        stem = f'agent_{name}' if isinstance(name, int) else name
        self.path = Path(directory) / f'{stem}.sqlite'
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.path, isolation_level=None)
            # FULL: the commit returns only after the data is on disk (fsync)
            self._db.execute('PRAGMA synchronous=FULL')
            self._db.execute('PRAGMA journal_mode=WAL')
            self._db.execute('CREATE TABLE IF NOT EXISTS state (id INTEGER PRIMARY KEY, '
                             'tick INTEGER, snapshot TEXT)')
        except (OSError, sqlite3.Error) as err:
            raise JournalError(f'{self.path}: cannot open the journal ({err})') from None
        self.commits = 0

    def load(self) -> tuple[int, dict[str, Any]] | None:
        """(tick, snapshot) of the last commit, or None for a new journal."""
        try:
            row = self._db.execute('SELECT tick, snapshot FROM state WHERE id = 1').fetchone()
        except sqlite3.Error as err:
            raise JournalError(f'{self.path}: cannot read the journal ({err})') from None
        if row is None:
            return None
        try:
            return int(row[0]), json.loads(row[1])
        except (TypeError, ValueError) as err:
            raise JournalError(f'{self.path}: corrupt snapshot ({err})') from None

    def commit(self, tick: int, snapshot: dict[str, Any]) -> None:
        """Replace the snapshot; durable when this returns."""
        text = json.dumps(snapshot, separators=(',', ':'))
        self._db.execute('INSERT OR REPLACE INTO state (id, tick, snapshot) VALUES (1, ?, ?)',
                         (tick, text))
        self.commits += 1

    def close(self) -> None:
        self._db.close()
