"""lb-faults: the fault scenarios over real DDS, each checked job by job (``make faults``).

``lb-faults [CASE ...] [--config F] [--out DIR] [--duration S] [--fault-at T] [--fault-ticks K]
[--eps E] [--tick-period P] [--real-config F] [--real-duration S]`` runs each case as real
processes with ``lb-launch`` (the partition: two launchers in two network namespaces,
``scripts/netns_hosts.sh``), reads its bag with the analysis, and prints one JSON table: per
case the jobs injected, completed, queued, in flight, held by a dead agent's journal, lost and
duplicated (both must be 0), and the ticks from the end of the fault back to
epsilon-consensus. Cases (default: all):

- ``baseline``: no fault (the reference level);
- ``kill_restart``: agent 3 is SIGKILLed at the fault tick and restarted from its journal;
- ``kill_no_restart``: agent 3 is SIGKILLed and stays dead; the others keep balancing
  (consensus is measured among them) and its jobs stay in its journal;
- ``host_kill_restart``: a process of three agents (``agent_host``) is SIGKILLed, restarted;
- ``source_restart``: the job source is SIGKILLed mid-stream and restarted from its journal:
  no job emitted twice or skipped;
- ``loss_dup``: 30 % of the incoming transfers, requests, acks and arrival batches are lost
  and 30 % taken twice, all run long;
- ``partition``: agents 0-2 on host 0 and 3-5 on host 1 (network namespaces joined by a
  bridge); host 1's link is set down for ``--fault-ticks`` and up again. Each side must
  balance within itself while cut, and the whole network come back to consensus after.

The real-job cases (``cli/faults_real.py``; ``--real-config``, default
``config/six_node_real.yaml``, for ``--real-duration`` seconds, default each case's own, 15-35
s) submit jobs with ``lb-submit --wait`` to workers and account for every one in the bag
(``lb-analyze``'s ``real_jobs`` and ``ledger``): keys submitted, accepted, refused by reason,
succeeded, failed, duplicates and lost (0), each case's checks and whether all held:

- ``real_worker_kill``: agent 4's sleep_worker SIGKILLed mid-job and restarted: its job runs
  again (attempts 2), every key succeeds once;
- ``real_agent_restart``: agent 4 SIGKILLed and restarted from its journal with its waiting
  and running jobs: every key succeeds, a second result of a key is a duplicate;
- ``real_submit_failover``: the agent lb-submit tries first is SIGSTOPped while it submits
  (continued before the run ends): its batches go to the others, every key succeeds;
- ``real_bad_input``: malformed lines (lb-submit), an oversized payload and a submission over
  ``max_jobs`` (the agent), commands not on a command_worker's allow-list (FAILED with the
  reason): each refused with its reason, the rest succeed, nothing accepted lost.

Consensus: the RMS load deviation sqrt(mean_i (x_i - xbar)^2) <= ``eps`` (load units) for
``HOLD`` ticks running; "back" is counted from the end of the fault (the restart, the heal).
Output: DIR/faults.json, DIR/faults.md (a table of the consensus cases, one of the real-job
cases), DIR/faults.png (the consensus cases) and each case's bag, logs and (real cases) jobs
file, lb-submit summary and lb-analyze report. Exit code 1 if a case failed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
import re
import shutil
import subprocess
import sys
import threading
import time
from typing import Any, Mapping, NamedTuple, Sequence, TYPE_CHECKING, TypedDict

import numpy as np

from lb_consensus.cli.errors import command, Parser
from lb_consensus.cli.faults_real import REAL_CASES, REAL_CONFIG
from lb_consensus.nodes.launch_plan import executable
from lb_consensus.core.scenario import load_scenario

if TYPE_CHECKING:
    from lb_consensus.analysis.run import Run

__all__ = ['CASES', 'main', 'run_case', 'recovery_ticks', 'rms_deviation']

CASES = ('baseline', 'kill_restart', 'kill_no_restart', 'host_kill_restart', 'source_restart',
         'loss_dup', 'partition') + REAL_CASES
HOLD = 10            # ticks in eps-consensus that count as being back
VICTIM = 3           # the agent killed
HOST_A, HOST_B = [0, 1, 2], [3, 4, 5]
REPO = Path(__file__).resolve().parents[2]
NETNS = REPO / 'scripts' / 'netns_hosts.sh'


class FaultError(RuntimeError):
    """A case could not be run (one line)."""


# -- measures (pure numpy) ----------------------------------------------------------------------

def rms_deviation(q: np.ndarray, p: np.ndarray, agents: list[int] | None = None) -> np.ndarray:
    """Per tick the RMS of x_i - xbar over ``agents`` (default all); q, p: (T, n)."""
    cols = slice(None) if agents is None else np.asarray(agents)
    q, p = q[:, cols], p[:, cols]
    x = q / p
    xbar = q.sum(axis=1) / p.sum(axis=1)
    return np.sqrt(((x - xbar[:, None]) ** 2).mean(axis=1))


def recovery_ticks(err: np.ndarray, after: int, eps: float, hold: int = HOLD) -> int | None:
    """Ticks from ``after`` to the first tick t >= after with err[t:t+hold] all <= eps."""
    ok = np.asarray(err) <= eps
    for t in range(max(after, 0), len(ok) - hold + 1):
        if ok[t:t + hold].all():
            return t - after
    return None


# -- running ------------------------------------------------------------------------------------

class _Launch:
    """An lb-launch child whose output is kept, and the moment it printed tick 0."""

    def __init__(self, args: list[str], env: dict, log: Path, prefix: Sequence[str] = ()) -> None:
        self.log = log
        self.lines: list[str] = []
        self.tick0: float | None = None  # time.monotonic() of tick 0
        self.proc = subprocess.Popen([*prefix, executable('lb-launch'), *args], env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None  # stdout=PIPE
        with open(self.log, 'w') as out:
            for line in self.proc.stdout:
                out.write(line)
                out.flush()
                self.lines.append(line)
                m = re.search(r'tick 0 at \+([0-9.]+) s', line) or \
                    re.search(r'tick 0 at ([+-][0-9.]+) s', line)
                if m and self.tick0 is None:
                    self.tick0 = time.monotonic() + float(m.group(1))

    def wait(self, timeout: float) -> int:
        try:
            code = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise FaultError(f'lb-launch did not finish within {timeout:.0f} s (log: '
                             f'{self.log})') from None
        self._reader.join(timeout=5)
        return code

    def text(self) -> str:
        return ''.join(self.lines)


def _netns(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(NETNS), *args], capture_output=True, text=True, timeout=60)
    if check and proc.returncode != 0:
        raise FaultError(f'netns_hosts.sh {" ".join(args)}: '
                         f'{(proc.stderr or proc.stdout).strip().splitlines()[-1:]}')
    return proc


def netns_available() -> str | None:
    """None if the partition case can run here, else why not."""
    if os.geteuid() != 0:
        return 'needs root (network namespaces)'
    if shutil.which('ip') is None:
        return "needs iproute2's ip"
    if not NETNS.exists():
        return f'{NETNS} is missing'
    return None


def run_case(case: str, out: Path, *, config: Path, duration: float, fault_at: int,
             fault_ticks: int, eps: float, tick_period: float = 0.1,
             env: dict | None = None, real_config: Path = REAL_CONFIG,
             real_duration: float | None = None) -> dict[str, Any]:
    """Run one case; its figures (see the module docstring). The real cases run
    ``real_config`` for ``real_duration`` seconds (None: the case's own, faults_real.SPECS)
    and take neither ``config``, ``duration`` nor the fault's ticks."""
    if case not in CASES:
        raise FaultError(f'case {case!r} is not one of {", ".join(CASES)}')
    if case in REAL_CASES:
        from lb_consensus.cli.faults_real import run_real_case

        return run_real_case(case, out, config=real_config, duration=real_duration,
                             tick_period=tick_period, env=env)
    env = dict(os.environ if env is None else env)
    work = out / case
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    bag = work / 'bag'
    common = [str(config), '--mode', 'jobs', '--duration', f'{duration:g}',
              '--tick-period', f'{tick_period:g}']
    at_s = f'{fault_at * tick_period:g}'
    extra = {'baseline': [], 'loss_dup': ['--fault-drop', '0.3', '--fault-duplicate', '0.3'],
             'kill_restart': ['--restart', '--kill', f'agent_{VICTIM}@{at_s}'],
             'kill_no_restart': ['--journal', '--kill', f'agent_{VICTIM}@{at_s}'],
             'host_kill_restart': ['--agents-per-process', '3', '--restart',
                                   '--kill', f'agents_3-5@{at_s}'],
             'source_restart': ['--restart', '--kill', f'job_source@{at_s}']}
    t0 = time.monotonic()
    timeout = duration + 120
    if case == 'partition':
        why = netns_available()
        if why:
            return {'case': case, 'skipped': why}
        bag = _partition(work, common, env, fault_at=fault_at, fault_ticks=fault_ticks,
                         tick_period=tick_period, timeout=timeout)
    else:
        launch = _Launch([*common, *extra[case], '--bag', str(work / 'bag')], env,
                         work / 'launch.log')
        code = launch.wait(timeout)
        if code != 0:
            raise FaultError(f'{case}: lb-launch exited with {code}; see {work / "launch.log"}')
    wall = time.monotonic() - t0
    result = _judge(case, bag, work, eps=eps, fault_at=fault_at, fault_ticks=fault_ticks)
    result['wall_s'] = round(wall, 1)
    return result


def _partition(work: Path, common: list[str], env: dict, *, fault_at: int, fault_ticks: int,
               tick_period: float, timeout: float) -> Path:
    """Two hosts in network namespaces; host 1 is cut off for fault_ticks; one merged bag."""
    prefix = f'lbf{os.getpid() % 10000}h'
    env = dict(env, ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET')
    _netns('down', '--prefix', prefix, check=False)
    _netns('up', '2', '--prefix', prefix)
    try:
        ns = [['ip', 'netns', 'exec', f'{prefix}{i}'] for i in (0, 1)]
        a = _Launch([*common, '--agents', '0-2', '--hosts', '2', '--bag', str(work / 'bag_a')],
                    env, work / 'launch_a.log', prefix=ns[0])
        b = _Launch([*common, '--agents', '3-5', '--secondary', '--bag', str(work / 'bag_b')],
                    env, work / 'launch_b.log', prefix=ns[1])
        deadline = time.monotonic() + 90
        while a.tick0 is None and time.monotonic() < deadline and a.proc.poll() is None:
            time.sleep(0.05)
        if a.tick0 is None:
            a.proc.kill()
            b.proc.kill()
            raise FaultError(f'partition: the run did not start; see {work}/launch_a.log')
        time.sleep(max(0.0, a.tick0 + fault_at * tick_period - time.monotonic()))
        _netns('cut', '1', '--prefix', prefix)
        cut = time.monotonic() - a.tick0
        time.sleep(max(0.0, a.tick0 + (fault_at + fault_ticks) * tick_period
                       - time.monotonic()))
        _netns('heal', '1', '--prefix', prefix)
        heal = time.monotonic() - a.tick0
        (work / 'cuts.json').write_text(json.dumps({
            'cut_s': round(cut, 3), 'heal_s': round(heal, 3),
            'cut_tick': int(cut / tick_period), 'heal_tick': int(heal / tick_period) + 1}))
        codes = (a.wait(timeout), b.wait(timeout))
        if any(codes):
            raise FaultError(f'partition: lb-launch exited with {codes}; see {work}')
    finally:
        _netns('down', '--prefix', prefix, check=False)
    merged = work / 'bag'
    proc = subprocess.run([executable('lb-bag'), 'merge', str(merged), str(work / 'bag_a'),
                           str(work / 'bag_b')], capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        raise FaultError(f'partition: lb-bag merge failed: {proc.stderr.strip()}')
    return merged


# -- judging ------------------------------------------------------------------------------------

def _restored_tick(log: Path, start_ns: int, period: float) -> int | None:
    """The tick at which a restarted node logged 'restored from' (its INFO time stamp)."""
    if not log.exists():
        return None
    m = re.search(r'\[INFO\] \[(\d+\.\d+)\] \[[^\]]+\]: restored from', log.read_text())
    if not m:
        return None
    return int((float(m.group(1)) * 1e9 - start_ns) / (period * 1e9)) + 1


class _Journal(TypedDict):
    """What a dead agent's journal holds at its last committed tick."""

    tick: int | None
    queued: int   # jobs in its queue
    pending: int  # jobs in its unacknowledged transfers


def _applied_after_journal(run: Run, path: Path) -> int:
    """Jobs of arrival batches the agent applied after its last commit and died before
    acknowledging: the bag infers them at the agent (its LoadStamped counted them), its
    journal does not have them, and the job source still holds them as unacknowledged."""
    from lb_consensus.core.journal import Journal

    last = Journal(path.parent, VICTIM).load() if path.exists() else None
    journaled = set(last[1].get('batches', [])) if last is not None else set()
    A = run.arrivals
    sizes = np.bincount(A['job_batch'], minlength=len(A['batch_id']))
    return int(sum(sizes[r] for r in run.arrived_jobs['acks_inferred'].tolist()
                   if int(A['target'][r]) == VICTIM and int(A['batch_id'][r]) not in journaled))


def _journal_jobs(path: Path) -> tuple[_Journal, list[int]]:
    """Jobs held in an agent's journal: its queue and its unacknowledged transfers; and the
    ids of the completions still in its outbox (done, maybe never reported)."""
    from lb_consensus.core.journal import Journal

    last = Journal(path.parent, int(path.stem.split('_')[1])).load() if path.exists() else None
    if last is None:
        return {'tick': None, 'queued': 0, 'pending': 0}, []
    snap = last[1]
    return ({'tick': last[0], 'queued': len(snap['queue']['jobs']),
             'pending': sum(len(jobs) for _, _, jobs, *_ in snap['pending'])},
            [int(j) for j in (snap.get('outbox') or {}).get('completed', [])])


class _Window(NamedTuple):
    """A case's fault as the bag shows it."""

    start: int          # the fault's tick (the partition: the cut)
    end: int            # back from it: the restart, the heal (0: no fault)
    agents: list[int]   # consensus is measured among them
    cuts: dict[str, Any] | None = None  # the partition's cut and heal times


def _judge(case: str, bag: Path, work: Path, *, eps: float, fault_at: int,
           fault_ticks: int) -> dict[str, Any]:
    """A case's result from its bag: the job ledger, the consensus error and its recovery."""
    from lb_consensus import analysis
    from lb_consensus.core import workload

    run = analysis.load_run(bag)
    led = analysis.ledger(run)
    assert led['kind'] == 'jobs', 'lb-faults launches every case in jobs mode'
    q = np.nan_to_num(run.filled('queue_length'))
    p = np.broadcast_to(np.asarray(run.scenario.agents.productivity, float), q.shape)
    logs = Path(f'{bag}.logs')
    window = _fault_window(case, run, work, logs, fault_at)
    err = rms_deviation(q, p, window.agents)
    res: dict[str, Any] = {'case': case, **_ledger_counts(led),
                           **_consensus(case, run, err, window, eps)}
    if case == 'kill_no_restart':
        res.update(_dead_journal(run, led, logs, window.agents))
    if case == 'partition':
        res['partition'] = _partition_sides(q, p, err, window)
    if case == 'source_restart' or run.scenario.arrivals.kind != 'none':
        res['source'] = _source_check(run, workload)
    res['unverified'] = led['unverified']
    res['passed'] = bool(res['lost'] == 0 and res['duplicated'] == 0 and led['balanced']
                         and res.get('journal_matches_bag', True)
                         and res['ticks_back_to_eps'] is not None
                         and res.get('source', {}).get('skipped_jobs', 0) == 0)
    return res


def _fault_window(case: str, run: Run, work: Path, logs: Path, fault_at: int) -> _Window:
    """Where the case's fault starts and ends in the bag, and whom consensus counts."""
    agents = list(range(run.n))
    if case in ('kill_restart', 'host_kill_restart'):
        victims = [VICTIM] if case == 'kill_restart' else HOST_B
        return _Window(fault_at, _back_tick(run.present[:, victims], fault_at), agents)
    if case == 'source_restart':
        back = _restored_tick(logs / 'job_source.log', run.start_ns, run.tick_period)
        return _Window(fault_at, back if back is not None else fault_at, agents)
    if case == 'kill_no_restart':
        return _Window(fault_at, fault_at, [i for i in agents if i != VICTIM])
    if case == 'partition':
        cuts = json.loads((work / 'cuts.json').read_text())
        return _Window(cuts['cut_tick'], cuts['heal_tick'], agents, cuts)
    return _Window(fault_at, 0 if case in ('baseline', 'loss_dup') else fault_at, agents)


def _back_tick(present: np.ndarray, fault_at: int) -> int:
    """The first tick after the kill at which every victim published again (present: (T, k)
    of the victims); ``fault_at`` if they never went missing or never came back."""
    gone = ~np.all(present, axis=1)
    after = np.flatnonzero(~gone[fault_at:]) + fault_at
    down = np.flatnonzero(gone[fault_at:])
    if len(down) and (after > fault_at + down[0]).any():
        return int(after[after > fault_at + down[0]][0])
    return fault_at


def _ledger_counts(led: Mapping[str, Any]) -> dict[str, Any]:
    """The ledger's jobs by status, the lost and the duplicated ones (both must be 0)."""
    st, c, gaps = led['status'], led['counts'], led['missing']
    dup_arrivals = sum(1 for p in led['problems'] if 'arrived' in p and 'times' in p)
    return {
        'jobs_injected': st['arrived'], 'initial': st['initial'], 'new': st['new'],
        'completed': st['completed'], 'queued': st['queued'], 'in_flight': st['in_flight'],
        'lost': c['lost'] + c['wrong_agent'],
        'duplicated': c['double_completion'] + c['from_nowhere'] + dup_arrivals,
        'ledger_balanced': led['balanced'], 'bag_complete': led['bag_complete'],
        'arrival_acks_inferred': led['arrival_acks_inferred'],
        'messages_missing': gaps['missing_transfers'] + gaps['missing_batches'],
        'problems': led['problems'][:3]}


def _consensus(case: str, run: Run, err: np.ndarray, w: _Window, eps: float) -> dict[str, Any]:
    """The RMS deviation before, at the peak of and after the fault; the ticks back to eps."""
    fault = case not in ('baseline', 'loss_dup')
    T = run.ticks
    return {
        'ticks': T, 'fault_tick': w.start if fault else None,
        'fault_end_tick': w.end if fault else None,
        'eps': eps,
        'err_before': _median(err, w.start - 30, w.start),
        'err_peak': float(err[w.start:].max()) if T > w.start else None,
        'err_final': float(err[-1]),
        'ticks_back_to_eps': recovery_ticks(err, w.end, eps),
        # and how much of the rest of the run it stays there
        'share_within_eps_after': round(float(np.mean(err[w.end:] <= eps)), 3)
        if T > w.end else None,
        'missing_agent_ticks': run.missing_ticks,
    }


def _dead_journal(run: Run, led: Mapping[str, Any], logs: Path,
                  agents: list[int]) -> dict[str, Any]:
    """kill_no_restart: the jobs the bag leaves queued at the dead agent are in its journal.

    Plus the completions of its last tick, if it died before reporting them; its pending
    transfers the bag shows accepted are the receivers' (a restart resolves them), the
    others are in flight. A kill between the last commit and the messages of that tick also
    leaves jobs of its pending transfers at it in the bag (the transfer never left) and jobs
    of its queue in flight to it (it accepted them, the acknowledgement never left)."""
    path = logs / 'journal' / f'agent_{VICTIM}.sqlite'
    held, outbox_completed = _journal_jobs(path)
    unreported = len(set(outbox_completed) - set(run.completions['id'].tolist()))
    unjournaled = _applied_after_journal(run, path)
    unsent, unacked = _caught_by_the_kill(run, path)
    there = led['held_at_end'][VICTIM]
    return {'held_by_dead_journal': held['queued'],
            'dead_journal': {**held, 'completed_unreported': unreported,
                             'applied_after_last_commit': unjournaled,
                             'transfers_never_sent': unsent, 'accepts_never_acked': unacked,
                             'bag_queued_there': there['queued'],
                             'bag_in_flight_from_it': there['in_flight_from']},
            'journal_matches_bag': held['queued'] + unreported + unjournaled + unsent -
            unacked == there['queued'],
            'consensus_among': agents}


def _caught_by_the_kill(run: Run, path: Path) -> tuple[int, int]:
    """The dead agent's jobs between its last commit and that tick's messages: in its
    journal's pending transfers but at it in the bag, and in its journal's queue but in
    flight (to it) in the bag."""
    from lb_consensus.analysis import ledger_states
    from lb_consensus.core.journal import Journal

    last = Journal(path.parent, VICTIM).load() if path.exists() else None
    if last is None:
        return 0, 0
    snap = last[1]
    states = ledger_states(run)[1]
    if states is None:  # (a jobs-mode bag always has them)
        return 0, 0

    def where(job: int) -> tuple[int, bool, int] | None:
        k = states.index_of.get(job)
        return None if k is None else (int(states.holder[k]), bool(states.in_flight[k]),
                                       int(states.completed[k]))
    pending = [int(j[0]) for _, _, jobs, *_ in snap['pending'] for j in jobs]
    queued = [int(j[0]) for j in snap['queue']['jobs']]
    unsent = sum(1 for j in pending if where(j) == (VICTIM, False, 0))
    unacked = sum(1 for j in queued if (w := where(j)) is not None and w[1] and not w[2])
    return unsent, unacked


def _partition_sides(q: np.ndarray, p: np.ndarray, err: np.ndarray,
                     w: _Window) -> dict[str, Any]:
    """Each host's RMS deviation within itself and of the whole, in the cut's second half."""
    lo, hi = (w.start + w.end) // 2, w.end
    sides: dict[str, Any] = {
        side: {'agents': ids, 'err_within_while_cut': _median(rms_deviation(q, p, ids), lo, hi),
               'err_whole_while_cut': _median(err, lo, hi)}
        for side, ids in (('host_0', HOST_A), ('host_1', HOST_B))}
    sides['timing'] = w.cuts
    return sides


def _median(v: np.ndarray, lo: int, hi: int) -> float | None:
    seg = v[max(lo, 0):max(hi, 0)]
    return float(np.median(seg)) if len(seg) else None


def _source_check(run, workload) -> dict[str, Any]:
    """Every scenario job due before the last acknowledged batch's tick was emitted once."""
    jobs = workload.generate_jobs(run.scenario)
    offset = workload.initial_jobs(run.scenario).count
    A = run.arrivals
    ids = A['job_id'] if len(A['batch_id']) else np.zeros(0, np.int64)
    acked = np.isin(A['batch_id'], run.arrival_acks['batch_id']) if len(A['batch_id']) \
        else np.zeros(0, bool)
    last = int(A['tick'][acked].max()) if acked.any() else -1
    due = offset + np.flatnonzero(jobs.ticks <= last)
    uniq, counts = np.unique(ids, return_counts=True)
    # a batch sent twice carries the same jobs under the same batch id: one emission
    by_batch: dict[int, set[int]] = {}
    for b, j in zip(A['batch_id'][A['job_batch']].tolist(), ids.tolist()):
        by_batch.setdefault(j, set()).add(b)
    return {'jobs_due': int(len(due)), 'jobs_emitted': int(len(uniq)),
            'skipped_jobs': int(len(np.setdiff1d(due, uniq))),
            'jobs_under_two_batch_ids': int(sum(len(v) > 1 for v in by_batch.values())),
            'batches_sent': int(len(A['batch_id'])),
            'batches_unacked': int(len(np.setdiff1d(A['batch_id'],
                                                    run.arrival_acks['batch_id'])))}


# -- report -------------------------------------------------------------------------------------

def _table(results: list[dict]) -> str:
    head = ('| case | injected | completed | queued | in flight | journal | lost | duplicated '
            '| fault ticks | back to ε (ticks) | within ε after | passed |')
    rows = [head, '|' + '---|' * 12]
    for r in results:
        if r['case'] in REAL_CASES:
            continue  # their own table
        if 'skipped' in r:
            rows.append(f'| {r["case"]} | skipped: {r["skipped"]} |' + ' |' * 10)
            continue
        span = (f'{r["fault_tick"]}–{r["fault_end_tick"]}' if r['fault_tick'] is not None
                else 'whole run' if r['case'] == 'loss_dup' else '—')
        rows.append(f'| {r["case"]} | {r["jobs_injected"]} | {r["completed"]} | {r["queued"]} '
                    f'| {r["in_flight"]} | {r.get("held_by_dead_journal", "—")} | {r["lost"]} '
                    f'| {r["duplicated"]} | {span} | {r["ticks_back_to_eps"]} '
                    f'| {100 * (r["share_within_eps_after"] or 0):.0f} % '
                    f'| {"yes" if r["passed"] else "NO"} |')
    return '\n'.join(rows)


def _real_table(results: list[dict]) -> str:
    """The real cases: keys submitted, accepted, refused by reason, succeeded, failed,
    duplicates, lost, keys run again and whether every check held."""
    rows = ['| case | keys submitted | accepted | refused (by reason) | succeeded | failed '
            '| duplicates | lost | run again | passed |', '|' + '---|' * 10]
    for r in results:
        if r['case'] not in REAL_CASES:
            continue
        why = ', '.join(f'{k} {v}' for k, v in sorted(r['refused_by_reason'].items()))
        failed = [k for k, ok in r['checks'].items() if not ok]
        rows.append(f'| {r["case"]} | {r["keys_submitted"]} | {r["accepted"]} | {r["refused"]}'
                    f'{f" ({why})" if why else ""} | {r["succeeded"]} | {r["failed"]} '
                    f'| {r["duplicates"]} | {r["lost"]} | {r.get("keys_run_again", "—")} '
                    f'| {"yes" if r["passed"] else "NO: " + "; ".join(failed)} |')
    return '\n'.join(rows)


def _said(r: dict) -> str:
    """A case's line on stderr."""
    if 'skipped' in r:
        return f'skipped ({r["skipped"]})'
    if r['case'] in REAL_CASES:
        return (f'{r["keys_submitted"]} keys, accepted {r["accepted"]}, refused {r["refused"]}, '
                f'succeeded {r["succeeded"]}, failed {r["failed"]}, duplicates '
                f'{r["duplicates"]}, lost {r["lost"]}, {"passed" if r["passed"] else "FAILED"}'
                f', {r["wall_s"]} s')
    return (f'injected {r["jobs_injected"]}, lost {r["lost"]}, duplicated {r["duplicated"]}, '
            f'back to eps in {r["ticks_back_to_eps"]} ticks, {r["wall_s"]} s')


def _plot(results: list[dict], out: Path) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from lb_consensus import analysis

    done = [r for r in results if 'skipped' not in r and r['case'] not in REAL_CASES]
    if not done:
        return
    fig, axes = plt.subplots(len(done), 1, figsize=(9, 2.2 * len(done)), sharex=True,
                             squeeze=False)
    for ax, r in zip(axes[:, 0], done):
        run = analysis.load_run(out / r['case'] / 'bag')
        q = np.nan_to_num(run.filled('queue_length'))
        p = np.broadcast_to(np.asarray(run.scenario.agents.productivity, float), q.shape)
        err = rms_deviation(q, p, r.get('consensus_among'))
        ax.semilogy(np.maximum(err, 1e-2), lw=0.8)
        ax.axhline(r['eps'], color='k', ls=':', lw=0.8)
        if r['fault_tick'] is not None:
            ax.axvspan(r['fault_tick'], r['fault_end_tick'], color='r', alpha=0.15)
        ax.set_ylabel('RMS dev')
        ax.set_title(f'{r["case"]}: lost {r["lost"]}, duplicated {r["duplicated"]}, back to '
                     f'ε in {r["ticks_back_to_eps"]} ticks', fontsize=9)
    axes[-1, 0].set_xlabel('tick')
    fig.tight_layout()
    fig.savefig(out / 'faults.png', dpi=110)
    plt.close(fig)


@command('lb-faults', FaultError)
def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog='lb-faults', description=__doc__.splitlines()[0])
    parser.add_argument('cases', nargs='*', help=f'default: all of {", ".join(CASES)}')
    parser.add_argument('--config', type=Path, default=REPO / 'config' / 'faults_six_node.yaml')
    parser.add_argument('--out', type=Path, default=Path('runs/faults'))
    parser.add_argument('--duration', type=float, default=30.0, help='seconds per case')
    parser.add_argument('--fault-at', type=int, default=120, help='tick of the fault')
    parser.add_argument('--fault-ticks', type=int, default=50,
                        help='ticks the partition lasts')
    parser.add_argument('--eps', type=float, default=8.0, help='RMS load deviation of '
                        'epsilon-consensus (load units)')
    parser.add_argument('--tick-period', type=float, default=0.1)
    parser.add_argument('--real-config', type=Path, default=REAL_CONFIG,
                        help='the scenario of the real-job cases')
    parser.add_argument('--real-duration', type=float, metavar='S',
                        help="seconds per real-job case (default: each case's own)")
    args = parser.parse_args(argv)
    cases = args.cases or list(CASES)
    bad = [c for c in cases if c not in CASES]
    if bad:
        raise FaultError(f'case {bad[0]!r} is not one of {", ".join(CASES)}')
    load_scenario(args.config)
    load_scenario(args.real_config)
    if args.real_duration is not None and not args.real_duration > 0:
        raise FaultError(f'--real-duration: {args.real_duration:g} is not allowed; expected '
                         'seconds > 0')
    if args.fault_at * args.tick_period >= args.duration:
        raise FaultError(f'--fault-at {args.fault_at} is after the run '
                         f'({args.duration:g} s of {args.tick_period:g} s ticks)')
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for case in cases:
        print(f'lb-faults: {case} ...', file=sys.stderr, flush=True)
        r = run_case(case, args.out, config=args.config.resolve(), duration=args.duration,
                     fault_at=args.fault_at, fault_ticks=args.fault_ticks, eps=args.eps,
                     tick_period=args.tick_period, real_config=args.real_config.resolve(),
                     real_duration=args.real_duration)
        results.append(r)
        print(f'lb-faults: {case}: {_said(r)}', file=sys.stderr, flush=True)
    (args.out / 'faults.json').write_text(json.dumps(results, indent=2))
    tables = [t(results) for t, kind in ((_table, False), (_real_table, True))
              if any((r['case'] in REAL_CASES) == kind for r in results)]
    (args.out / 'faults.md').write_text('# lb-faults\n\n' + '\n\n'.join(tables) + '\n')
    _plot(results, args.out)
    print(json.dumps(results, indent=2))
    print(f'lb-faults: table in {args.out / "faults.md"}, plot {args.out / "faults.png"}',
          file=sys.stderr)
    failed = [r['case'] for r in results if 'skipped' not in r and not r['passed']]
    if failed:
        print(f'lb-faults: FAILED {", ".join(failed)}', file=sys.stderr)
    return 1 if failed else 0


if __name__ == '__main__':
    sys.exit(main())
