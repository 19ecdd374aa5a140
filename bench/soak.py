"""Soak benchmark: 16 agents over DDS for 30 minutes; memory stays flat, the job ledger balances.

    .venv/bin/python bench/soak.py [--out runs/bench/soak.json] [--minutes M]
        [--interval S] [--tick-period P] [--recorder-nice N] [--keep]

Runs ``lb-launch config/soak_16.yaml --mode jobs --duration S --tick-period P --bag DIR``
(one process per agent; ROS_DOMAIN_ID from the environment, else 10 + pid % 90) and, while
it runs, samples VmRSS and CPU time of every child of lb-launch (/proc) every 10 s, checks
the job ledger every ``--interval`` seconds (default 60, a tenth of the soak when shorter;
one line per check on stderr). At the end: the ledger of the closed bag, a linear fit of
RSS against time per process after the warm-up (first 20 % of the ticking), two PNGs
next to --out (``<stem>_memory.png``: RSS vs time; ``<stem>_ledger.png``: jobs arrived /
completed / queued at each check), and the JSON (see bench/README.md).

A live check copies the bag directory (the recorder flushes a chunk about every second; the
copy has no footer and may end inside a chunk), repairs the copy (``bags.reindex``) and runs
``analysis.load_run`` + ``analysis.ledger`` in a niced subprocess. A raw snapshot does not
balance (measured): the recorder takes each topic in its own DDS reader, so at the cut
some topics are ahead of others (a TransferAck without its JobTransfer, a transfer of a
job whose ArrivalAck is not in yet, an agent's LoadStamped without the ack it sent just
before); and a recorder short of CPU falls behind most on its busiest topic,
lb/arrival_ack (its executor takes one message per ready topic per round). So a check
judges the run up to a cut tick: the last tick of every agent's LoadStamped and of the
arrival acks that the snapshot holds, less ``CUT_MARGIN_S``. Loads, transfers, acks,
completions and delays of later ticks are dropped (arrival batches up to the cut + 1, as
the source sends a tick's batch a quarter tick early), as if the run had ended at the
cut. The final check takes the closed bag whole. Memory is flat when the fitted growth
after the warm-up is under ``FLAT_MIB``.

The bag recorder is the instrument. Before it took everything queued on a topic in each
callback, a starved recorder fell behind on lb/arrival_ack until its reader queue
(keep-last 1000) overflowed, and the ledger reported the jobs of the lost acks as "from
nowhere" (3-minute runs at a load average of 5-12: a third of the acks missing, also in the
closed bag). ``--recorder-nice N`` (default 0: leave it) still gives every thread of the
recorder nice N once discovery is done (needs CAP_SYS_NICE, else a warning); the 30-minute
figures in bench/README.md were measured at -10, before that fix.

The final check also compares what the bag
holds with what the nodes say they sent (loads, transfers, arrival batches).
"""

from __future__ import annotations

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')  # before numpy: no spinning BLAS threads

import argparse  # noqa: E402
from dataclasses import replace  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
from pathlib import Path  # noqa: E402
import shutil  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import children, emit, proc_stat  # noqa: E402
from lb_consensus.core.scenario import load_scenario  # noqa: E402

CONFIG = REPO / 'config' / 'soak_16.yaml'
KINDS = ('load_agent', 'topology_manager', 'job_source', 'bag_recorder')
WARMUP = 0.2      # the first 20 % of the ticking is not fitted
FLAT_MIB = 5.0    # flat: RSS grows by less than this after the warm-up (fitted)
CUT_MARGIN_S = 2.0  # a live check judges up to this long before the last complete tick
SAMPLE_S = 10.0   # RSS / CPU sampling period (at most; the check interval when shorter)


# -- /proc ----------------------------------------------------------------------------------

def rss_cpu(pid: int) -> tuple[float, float] | None:
    """(VmRSS MiB, utime + stime s) of a live process, None when gone."""
    got = proc_stat(pid)
    return None if got is None else (got[1], got[0])


def renice(pid: int, nice: int) -> bool:
    """Set the nice value of every thread of ``pid`` (its DDS threads too)."""
    try:
        for tid in os.listdir(f'/proc/{pid}/task'):
            os.setpriority(os.PRIO_PROCESS, int(tid), nice)
        return True
    except OSError:  # not permitted (no CAP_SYS_NICE for a negative value), or gone
        return False


def process_name(pid: int) -> str:
    """``agent_<i>``, or the executable's name (topology_manager, job_source, ...)."""
    try:
        with open(f'/proc/{pid}/cmdline', 'rb') as f:
            argv = f.read().decode(errors='replace').split('\0')
    except OSError:
        return ''
    for a in argv:
        if a.startswith('agent_id:='):
            return f'agent_{a.split("=", 1)[1]}'
    exes = [Path(a).name for a in argv[:2]]
    return next((k for k in KINDS if k in exes), exes[-1] if exes else '')


def kind_of(name: str) -> str:
    return 'load_agent' if name.startswith('agent_') else name


# -- the ledger of a (live) bag: runs in a subprocess ---------------------------------------

def cut_run(run, cut: int):
    """``run`` as if it had ended at tick ``cut``: later loads and events dropped."""
    def keep(d: dict, mask) -> dict:
        return {k: v[mask] for k, v in d.items()}

    T = cut + 1
    A = run.arrivals
    kb = A['tick'] <= cut + 1  # the source sends tick t's batches a quarter tick before t
    new_row = np.cumsum(kb) - 1
    kj = kb[A['job_batch']] if len(A['job_batch']) else np.zeros(0, dtype=bool)
    arrivals = {**keep({k: A[k] for k in ('batch_id', 'target', 'tick')}, kb),
                **{k: v[kj] for k, v in A.items() if k.startswith('job_')}}
    arrivals['job_batch'] = new_row[A['job_batch'][kj]]
    aa = run.arrival_acks
    arrival_acks = keep(aa, (aa['tick'] <= cut) & np.isin(aa['batch_id'],
                                                          arrivals['batch_id']))
    tr, tj = run.transfers, run.transfer_jobs
    kt = tr['tick'] <= cut
    new_tr = np.cumsum(kt) - 1
    ktj = kt[tj['transfer']] if len(tj['transfer']) else np.zeros(0, dtype=bool)
    transfer_jobs = keep(tj, ktj)
    transfer_jobs['transfer'] = new_tr[tj['transfer'][ktj]]
    transfers = keep(tr, kt)
    key = transfers['sender'] * (1 << 40) + transfers['transfer_id']
    acks = keep(run.acks, (run.acks['tick'] <= cut) & np.isin(
        run.acks['sender'] * (1 << 40) + run.acks['transfer_id'], key))
    ko = run.topo_tick <= cut
    return replace(
        run, ticks=T, loads={k: v[:T] for k, v in run.loads.items()},
        present=run.present[:T], stamp_ns=run.stamp_ns[:T], recv_ns=run.recv_ns[:T],
        topo_present=run.topo_present[:T], topo_tick=run.topo_tick[ko],
        topo_src=run.topo_src[ko], topo_dst=run.topo_dst[ko], arrivals=arrivals,
        arrival_acks=arrival_acks, transfers=transfers, transfer_jobs=transfer_jobs, acks=acks,
        completions=keep(run.completions, run.completions['tick'] <= cut),
        delays=keep(run.delays, run.delays['tick'] <= cut))


def check_main(bag: str, live: bool) -> int:
    """One JSON line: the ledger of ``bag`` (live: reindexed and judged up to the cut)."""
    from lb_consensus import analysis, bags

    t0 = time.monotonic()
    out: dict = {}
    try:
        if live:
            bags.reindex(bag)
        run = analysis.load_run(bag)
        out['ticks_in_bag'] = run.ticks
        out['messages'] = run.message_count
        out['missing_agent_ticks'] = run.missing_ticks
        if live:
            last = np.where(run.present.any(axis=0),
                            run.ticks - 1 - np.argmax(run.present[::-1], axis=0), -1)
            acked = run.arrival_acks['tick']
            heard = min(int(last.min()), int(acked.max()) if len(acked) else run.ticks)
            cut = heard - math.ceil(CUT_MARGIN_S / run.tick_period)
            if cut < 0:
                raise analysis.AnalysisError('no tick every agent has published yet')
            out['cut_tick'] = cut
            run = cut_run(run, cut)
        led = analysis.ledger(run)
        out.update(balanced=led['balanced'], lost=led['counts']['lost'],
                   duplicated=led['counts']['double_completion'], counts=led['counts'],
                   status=led['status'], problems=led['problems'][:3],
                   listed={k: v[:3] for k, v in led['listed'].items() if v},
                   unacked_batches=led['arrival_batches']['unacked'],
                   in_bag={'loads': int(run.present.sum()),
                           'transfers': led['transfers']['sent'],
                           'arrival_batches': led['arrival_batches']['sent']})
    except analysis.AnalysisError as err:
        out.update(balanced=False, error=str(err))
    out['check_s'] = round(time.monotonic() - t0, 2)
    print(json.dumps(out), flush=True)
    return 0


# -- the soak -------------------------------------------------------------------------------

class Checker:
    """One ledger check at a time, in a niced subprocess, on a copy of the live bag."""

    def __init__(self, work: Path) -> None:
        self.work = work
        self.proc: subprocess.Popen | None = None
        self.started = 0.0
        self.snap: Path | None = None
        self.k = 0

    def start(self, bag: Path, t: float, live: bool = True) -> None:
        target = bag
        if live:
            self.k += 1
            self.snap = target = self.work / f'snapshot_{self.k}'
            shutil.copytree(bag, target)
        self.started = t
        self.proc = subprocess.Popen(
            [sys.executable, __file__, '--check', str(target)] + (['--live'] if live else []),
            stdout=subprocess.PIPE, text=True, preexec_fn=lambda: os.nice(19))

    def busy(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def result(self) -> dict | None:
        """The finished check's result (once), None while none is done."""
        if self.proc is None or self.busy():
            return None
        text = self.proc.stdout.read()
        self.proc.stdout.close()
        self.proc = None
        if self.snap is not None:
            shutil.rmtree(self.snap, ignore_errors=True)
            self.snap = None
        try:
            got = json.loads(text.strip().splitlines()[-1])
        except (IndexError, json.JSONDecodeError):
            got = {'balanced': False, 'error': 'the check printed no result'}
        got.setdefault('judged_tick', got.get('cut_tick', got.get('ticks_in_bag', 0) - 1))
        return {'t_s': round(self.started, 1), **got}


def fit(samples: list, window: tuple[float, float]) -> dict:
    """Linear fit of RSS against time in ``window`` (after the warm-up, up to the last
    tick): slope (MiB/h) and growth over the window (MiB); and the CPU (cores) in the
    window's two halves (a per-tick cost that grows is a leak too)."""
    t, r, cpu = (np.asarray(v) for v in zip(*samples))
    sel = (t >= window[0]) & (t <= window[1])
    out = {'rss_mib_first': round(float(r[0]), 1), 'rss_mib_last': round(float(r[-1]), 1),
           'rss_mib_max': round(float(r.max()), 1), 'samples_fitted': int(sel.sum())}
    if sel.sum() < 3 or np.ptp(t[sel]) <= 0:
        return {**out, 'slope_mib_per_h': None, 'growth_mib': None, 'flat': None}
    slope, icpt = np.polyfit(t[sel] / 3600, r[sel], 1)
    growth = slope * np.ptp(t[sel]) / 3600
    base = slope * t[sel][0] / 3600 + icpt
    ts, cs = t[sel], cpu[sel]
    h = len(ts) // 2
    out['cpu_cores_halves'] = [round(float((c[-1] - c[0]) / (x[-1] - x[0])), 4)
                               for x, c in ((ts[:h + 1], cs[:h + 1]), (ts[h:], cs[h:]))]
    return {**out, 'rss_mib_after_warmup': round(float(r[sel][0]), 1),
            'slope_mib_per_h': round(float(slope), 3), 'growth_mib': round(float(growth), 3),
            'growth_pct': round(float(100 * growth / base), 2),
            'raw_growth_mib': round(float(r[sel][-1] - r[sel][0]), 2),
            'flat': bool(growth < FLAT_MIB)}


def memory_report(samples: dict[str, list], window: tuple[float, float]) -> tuple[dict, dict]:
    """Per process (name -> fit) and per kind (the worst and the median of its processes)."""
    per = {name: fit(s, window)
           for name, s in sorted(samples.items()) if len(s) >= 2}
    kinds: dict = {}
    for kind in KINDS + ('lb_launch',):
        fits = [f for name, f in per.items() if kind_of(name) == kind]
        if not fits:
            continue
        ok = [f for f in fits if f['slope_mib_per_h'] is not None]

        def stat(key: str, fn=max) -> float | None:
            vals = [f[key] for f in ok]
            return round(float(fn(vals)), 3) if vals else None

        kinds[kind] = {'processes': len(fits),
                       'rss_mib_last_median': round(float(np.median(
                           [f['rss_mib_last'] for f in fits])), 1),
                       'slope_mib_per_h_max': stat('slope_mib_per_h'),
                       'slope_mib_per_h_median': stat('slope_mib_per_h', np.median),
                       'growth_mib_max': stat('growth_mib'),
                       'growth_mib_median': stat('growth_mib', np.median),
                       'growth_pct_max': stat('growth_pct'),
                       'cpu_cores_halves_sum': [round(sum(f['cpu_cores_halves'][k]
                                                          for f in ok), 3) for k in (0, 1)],
                       'flat': bool(ok) and all(f['flat'] for f in ok)}
    return per, kinds


def plots(samples: dict[str, list], checks: list[dict], stem: Path,
          window: tuple[float, float], period: float) -> list:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    paths = []
    fig, ax = plt.subplots(figsize=(9, 5))
    for name, s in sorted(samples.items()):
        if not s:
            continue
        t = np.array([x[0] for x in s]) / 60
        r = [x[1] for x in s]
        agent = name.startswith('agent_')
        ax.plot(t, r, color='0.6' if agent else None, lw=0.7 if agent else 1.6,
                label=('load_agent (each)' if name == 'agent_0' else None) if agent else name)
    for x, text in zip(window, ('end of warm-up', 'last tick')):
        ax.axvline(x / 60, ls=':', color='k', lw=0.8)
        ax.text(x / 60, ax.get_ylim()[1], f' {text}', fontsize=7, va='top')
    ax.set(xlabel='minutes since lb-launch started', ylabel='VmRSS (MiB)',
           title='soak: resident memory per process')
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(stem.with_name(stem.name + '_memory.png'))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    ok = [c for c in checks if 'status' in c]
    fig, ax = plt.subplots(figsize=(9, 5))
    if ok:
        t = [c['judged_tick'] * period / 60 for c in ok]
        st = [c['status'] for c in ok]
        ax.plot(t, [s['arrived'] for s in st], 'o-', label='jobs arrived (initial + injected)')
        ax.plot(t, [s['completed'] for s in st], 'o-', label='completed')
        ax2 = ax.twinx()
        ax2.plot(t, [s['queued'] + s['in_flight'] for s in st], 's--', color='C2',
                 label='queued + in flight (right)')
        ax2.set_ylabel('jobs queued + in flight')
        ax2.legend(loc='lower right', fontsize=8)
        bad = [x for x, c in zip(t, ok) if not c['balanced']]
        if bad:
            ax.plot(bad, [0] * len(bad), 'rx', ms=10, label='not balanced')
    ax.set(xlabel='minutes of ticking (the tick each check judged up to; last: final bag)',
           ylabel='jobs', title='soak: job ledger at each check')
    ax.legend(loc='upper left', fontsize=8)
    fig.tight_layout()
    paths.append(stem.with_name(stem.name + '_ledger.png'))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return [str(p) for p in paths]


def _brief(c: dict) -> str:
    if 'status' not in c:
        return f'ERROR {c.get("error", "?")}'
    s = c['status']
    return (f'{"balanced" if c["balanced"] else "NOT BALANCED"} up to tick '
            f'{c["judged_tick"]}: {s["new"]} injected, '
            f'{s["completed"]} completed, {s["queued"]} queued, {s["in_flight"]} in flight, '
            f'lost {c["lost"]}, duplicated {c["duplicated"]}, {c["unacked_batches"]} batches '
            f'without ack ({c["check_s"]:.1f} s)')


def soak(args: argparse.Namespace) -> dict:
    duration = args.minutes * 60
    interval = args.interval or min(60.0, duration / 10)
    sample_s = min(SAMPLE_S, interval)
    domain = os.environ.get('ROS_DOMAIN_ID') or str(10 + os.getpid() % 90)
    env = {**os.environ, 'ROS_DOMAIN_ID': domain, 'OPENBLAS_NUM_THREADS': '1',
           'ROS_AUTOMATIC_DISCOVERY_RANGE': os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE',
                                                           'LOCALHOST')}
    work = Path(tempfile.mkdtemp(prefix='lb_soak_'))
    bag = work / 'bag'
    log = work / 'lb-launch.log'
    cmd = [str(Path(sys.executable).parent / 'lb-launch'), str(CONFIG), '--mode', 'jobs',
           '--duration', repr(duration), '--tick-period', repr(args.tick_period),
           '--bag', str(bag)]
    print(f'soak: {args.minutes:g} min, checks every {interval:g} s, ROS_DOMAIN_ID={domain}, '
          f'work dir {work}', file=sys.stderr, flush=True)
    last_arrival = load_scenario(CONFIG).arrivals.window[1]
    if duration / args.tick_period > last_arrival + 1:
        print(f'soak: warning: the arrivals of {CONFIG.name} end at tick {last_arrival}; the '
              'rest of the soak drains the queues (widen arrivals.window)', file=sys.stderr)
    samples: dict[str, list] = {}
    checks: list[dict] = []
    checker = Checker(work)
    t0 = time.monotonic()
    with open(log, 'w') as f:
        launch = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
    next_sample = next_check = 0.0
    tick0 = None
    reniced = args.recorder_nice
    try:
        while launch.poll() is None:
            now = time.monotonic() - t0
            if now >= next_sample:
                next_sample += sample_s
                for pid in [launch.pid, *children(launch.pid)]:
                    got = rss_cpu(pid)
                    name = 'lb_launch' if pid == launch.pid else process_name(pid)
                    if got is not None and name:
                        samples.setdefault(name, []).append((round(now, 1), *got))
            if tick0 is None and 'processes discovered in' in log.read_text():
                tick0 = now + 0.5
                next_check = now + interval
                rec = [p for p in children(launch.pid) if process_name(p) == 'bag_recorder']
                if args.recorder_nice and not (rec and renice(rec[0], args.recorder_nice)):
                    print(f'soak: could not renice bag_recorder to {args.recorder_nice}',
                          file=sys.stderr, flush=True)
                    reniced = 0
            done = checker.result()
            if done is not None:
                checks.append(done)
                print(f'soak: check {len(checks)} at {done["t_s"]:.0f} s: {_brief(done)}',
                      file=sys.stderr, flush=True)
            if tick0 is not None and now >= next_check and not checker.busy():
                next_check += interval * math.ceil((now - next_check + 1e-9) / interval)
                if (bag / 'metadata.yaml').exists():
                    checker.start(bag, now)
            time.sleep(0.5)
    finally:
        if launch.poll() is None:
            launch.send_signal(signal.SIGINT)
            launch.wait(60)
        while checker.busy():
            time.sleep(0.5)
        done = checker.result()
        if done is not None:
            checks.append(done)
            print(f'soak: check {len(checks)} at {done["t_s"]:.0f} s: {_brief(done)}',
                  file=sys.stderr, flush=True)
    wall = time.monotonic() - t0
    print(f'soak: lb-launch exited with code {launch.returncode} after {wall:.0f} s; '
          'checking the final bag', file=sys.stderr, flush=True)
    final = {'error': 'no bag'}
    if bag.exists():
        checker.start(bag, wall, live=False)
        while checker.busy():
            time.sleep(0.5)
        final = checker.result()
        print(f'soak: final bag: {_brief(final)}', file=sys.stderr, flush=True)
    ticks = max(1, int(duration / args.tick_period))
    summaries = []
    sfile = work / 'bag.logs' / 'summaries.json'
    if sfile.exists():
        summaries = json.loads(sfile.read_text())
    agents = [s for s in summaries if 'agent' in s]
    published = sum(s['ticks_published'] for s in agents)
    source = next((s for s in summaries if s.get('node') == 'job_source'), {})
    # what the nodes say they sent: the final bag is complete when it holds all of it
    sent = {'loads': published,
            'transfers': sum(s['counters']['transfers_sent'] for s in agents),
            'arrival_batches': source.get('batches')}
    late = sum(s['late_phases'] for s in agents)
    window = ((tick0 or 0.0) + WARMUP * duration, (tick0 or 0.0) + duration)
    per, kinds = memory_report(samples, window)
    stem = Path(args.out).with_suffix('')
    stem.parent.mkdir(parents=True, exist_ok=True)
    pngs = plots(samples, checks + [final], stem, window, args.tick_period)
    live_ok = [c for c in checks if c.get('balanced')]
    report = {
        'bench': 'soak', 'scenario': str(CONFIG.relative_to(REPO)),
        'agents': 16, 'processes_per_agent': 1, 'tick_period_s': args.tick_period,
        'minutes': args.minutes, 'ticks': ticks, 'ros_domain_id': int(domain),
        'bag_recorder_nice': reniced,
        'lb_launch_exit_code': launch.returncode, 'wall_s': round(wall, 1),
        'discovery_s': round(tick0 - 0.5, 1) if tick0 else None,
        'ticks_published': published, 'ticks_expected': ticks * len(agents),
        'missed_tick_rate': round(late / (2 * published), 5) if published else None,
        'bag_mib': round(sum(p.stat().st_size for p in bag.iterdir()) / 2**20, 1)
        if bag.exists() else None,
        'memory': {'fit_window_s': [round(x, 1) for x in window],
                   'flat_threshold_mib': FLAT_MIB,
                   'sample_period_s': sample_s, 'kinds': kinds, 'processes': per,
                   'all_flat': bool(kinds) and all(k['flat'] for k in kinds.values())},
        'ledger': {'check_interval_s': interval, 'cut_margin_s': CUT_MARGIN_S,
                   'checks': len(checks), 'balanced_checks': len(live_ok),
                   'all_balanced': bool(checks) and len(live_ok) == len(checks),
                   'final': final, 'final_balanced': bool(final.get('balanced')),
                   'final_sent_by_nodes': sent,
                   'final_bag_complete': final.get('in_bag') == sent,
                   'history': checks},
        'pngs': pngs,
    }
    report['pass'] = bool(report['memory']['all_flat'] and report['ledger']['all_balanced']
                          and report['ledger']['final_balanced'])
    if args.keep:
        print(f'soak: kept {work}', file=sys.stderr)
    else:
        shutil.rmtree(work, ignore_errors=True)
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--out', default='runs/bench/soak.json')
    ap.add_argument('--minutes', type=float, default=30.0)
    ap.add_argument('--interval', type=float, help='seconds between ledger checks '
                    '(default 60, a tenth of the soak when shorter)')
    ap.add_argument('--tick-period', type=float, default=0.2)
    ap.add_argument('--recorder-nice', type=int, default=0, metavar='N',
                    help='nice value for the bag recorder (default 0: leave it)')
    ap.add_argument('--keep', action='store_true', help='keep the bag and the logs')
    ap.add_argument('--check', help=argparse.SUPPRESS)
    ap.add_argument('--live', action='store_true', help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.check:
        return check_main(args.check, args.live)
    emit(soak(args), args.out)
    return 0


if __name__ == '__main__':
    sys.exit(main())
