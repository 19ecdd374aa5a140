"""Real jobs without ROS: ids, the checks of a submission and the results' statuses.

A real job is submitted by a client (``lb-submit``, the SubmitJobs service of any agent)
with a key, an optional cost (work units: ticks on an agent of productivity 1) and a
payload that a worker runs. The rules, shared by the agents, the workers, ``lb-submit`` and
the analysis:

* **Ids.** Every accepted copy of a job gets its own network id, ``job_id(agent, seq)``:
  bit 62 set (a simulated job's id never has it; ids stay in int64, as the analysis'
  arrays hold them), the accepting agent and its sequence number (journaled). So the
  ledger follows each copy exactly as it follows a simulated job (in one queue, in one
  transfer, running, or ended).
* **Keys.** An agent refuses a key it has accepted before (``duplicate key``). The same key
  accepted by two agents (a client that retried elsewhere after a lost answer) is two
  copies: both may run (at least once), the analysis counts the key's first success once
  and every further result for the key as a duplicate (exactly-once counting).
* **Checks** (``check_submission``): a key that is empty or longer than ``MAX_KEY_CHARS``;
  a cost that is not a finite number > 0; a payload over ``Limits.max_payload_bytes``; a
  queue over ``Limits.max_jobs`` jobs or ``Limits.max_work`` work units; an agent that is
  stopping. Each refusal is one of ``REASONS``' texts, followed by the value where there is
  one.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

__all__ = ['EXECUTORS', 'REAL_BIT', 'MAX_KEY_CHARS', 'Limits', 'REASONS', 'STATUSES', 'job_id',
           'is_real', 'agent_of', 'check_submission']

REAL_BIT = 1 << 62
# who serves an agent's queue: the paper's p_i per tick, or a worker (ExecuteJob)
EXECUTORS = ('simulated', 'action')
_AGENT_SHIFT = 40  # 2^40 submissions per agent, 2^22 agents
MAX_KEY_CHARS = 256

# the first words of every refusal (SubmitJobs' reasons), as lb-submit groups them
REASONS = ('bad key', 'bad cost', 'payload too large', 'duplicate key', 'queue full (jobs)',
           'queue full (work)', 'agent stopping')
# JobResult / JobOutcome status constants, by name
STATUSES = {0: 'succeeded', 1: 'failed', 2: 'timed_out', 3: 'cancelled'}


def job_id(agent: int, seq: int) -> int:
    """The network id of the ``seq``-th job that agent ``agent`` accepted."""
    if not 0 <= agent < 1 << (62 - _AGENT_SHIFT) or not 0 <= seq < 1 << _AGENT_SHIFT:
        raise ValueError(f'job_id: agent {agent} / seq {seq} out of range')
    return REAL_BIT | agent << _AGENT_SHIFT | seq


def is_real(job: int) -> bool:
    """Whether a job id is a submitted (real) job's."""
    return bool(job & REAL_BIT)


def agent_of(job: int) -> int:
    """The agent that accepted a real job."""
    return (job & ~REAL_BIT) >> _AGENT_SHIFT


@dataclass(frozen=True)
class Limits:
    """An agent's bounds for submissions (its node parameters)."""

    max_jobs: int = 10_000          # jobs waiting at the agent (its queue and inbox)
    max_work: float = 1e6           # their work units
    max_payload_bytes: int = 65_536

    def __post_init__(self) -> None:
        if self.max_jobs < 1 or not (self.max_work > 0) or self.max_payload_bytes < 0:
            raise ValueError(f'submission limits: {self} is not allowed; expected '
                             'max_jobs >= 1, max_work > 0, max_payload_bytes >= 0')


def check_submission(key: str, cost: float, payload_bytes: int, *, limits: Limits,
                     queued_jobs: int, queued_work: float, seen: bool,
                     stopping: bool = False) -> str:
    """Why a job cannot be accepted ('' if it can): the first rule it breaks.

    ``cost`` is the cost it would be queued with (the client's, or the agent's default);
    ``queued_jobs`` / ``queued_work`` what the agent holds with the batch's jobs accepted
    so far; ``seen`` whether the agent accepted ``key`` before.
    """
    if stopping:
        return 'agent stopping'
    if not key or len(key) > MAX_KEY_CHARS:
        return (f'bad key: {key!r} is not allowed; expected 1..{MAX_KEY_CHARS} characters'
                if key else 'bad key: empty; expected 1..256 characters')
    if not (isinstance(cost, (int, float)) and math.isfinite(cost) and cost > 0):
        return f'bad cost: {cost!r} is not allowed; expected a finite number > 0'
    if payload_bytes > limits.max_payload_bytes:
        return (f'payload too large: {payload_bytes} bytes; at most '
                f'{limits.max_payload_bytes}')
    if seen:
        return f'duplicate key: {key!r} was accepted before'
    if queued_jobs + 1 > limits.max_jobs:
        return f'queue full (jobs): {queued_jobs} waiting; at most {limits.max_jobs}'
    if queued_work + cost > limits.max_work:
        return (f'queue full (work): {queued_work:.6g} + {cost:.6g} work units; at most '
                f'{limits.max_work:.6g}')
    return ''
