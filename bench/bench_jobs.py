"""JobQueues at the paper's scale: add / serve / transfer, ms per tick and peak RSS."""

from __future__ import annotations

import resource
import sys
import time

import numpy as np

from lb_consensus.core.jobs import JobQueues


def _benchmark(n: int = 1024, n_jobs: int = 10**6, ticks: int = 2000, links: int = 3000,
               spread: int = 0, seed: int = 1, round_up: bool = False) -> float:
    """Time add / serve / transfer at the paper's scale and print ms per tick and peak RSS.

    Jobs go to uniformly random agents with complexities Exp(1): all at tick 0, or with
    ``spread`` > 0 at uniformly random ticks in [0, spread) (the paper's two cases).
    Per tick: p ~ U[0.5, 1.5], ``links`` random links with amounts ~ U[0, 1]; with
    ``round_up`` the transfers round up stochastically (uniforms from a second stream, so
    the other draws are the same either way). Returns the mean ms per tick.
    """
    rng = np.random.default_rng(seed)
    ru_rng = np.random.default_rng([seed, 1])
    q = JobQueues(n, capacity=n_jobs)
    agents = rng.integers(0, n, n_jobs)
    cx = rng.exponential(1.0, n_jobs)
    arrive = np.sort(rng.integers(0, max(spread, 1), n_jobs))
    cuts = np.searchsorted(arrive, np.arange(ticks + 1))
    t0 = time.perf_counter()
    q.add(agents[:cuts[1]], np.arange(cuts[1]), cx[:cuts[1]], 0)
    t_add = time.perf_counter() - t0
    t_serve = np.zeros(ticks)
    t_xfer = np.zeros(ticks)
    busy = np.zeros(ticks, bool)
    moved = 0
    moved_work = 0.0
    asked_work = 0.0
    for t in range(ticks):
        p = rng.uniform(0.5, 1.5, n)
        src = rng.integers(0, n, links)
        tgt = (src + rng.integers(1, n, links)) % n
        amt = rng.uniform(0.0, 1.0, links)
        ru = ru_rng.random(links) if round_up else None
        a = time.perf_counter()
        if t and cuts[t + 1] > cuts[t]:
            sl = slice(cuts[t], cuts[t + 1])
            q.add(agents[sl], np.arange(sl.start, sl.stop), cx[sl], t)
        busy[t] = q.total_queued_count() > 0
        q.serve(p, t)
        b = time.perf_counter()
        m = q.transfer(src, tgt, amt, tick=t, round_up=ru)
        t_xfer[t] = time.perf_counter() - b
        moved += m.total_count
        if busy[t]:
            moved_work += m.total_work
            asked_work += float(amt.sum())
        t_serve[t] = b - a
    a = time.perf_counter()
    led = q.check()
    t_check = time.perf_counter() - a
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    tot = t_serve + t_xfer
    ms = 1e3
    print(f'agents {n}, jobs {n_jobs}, ticks {ticks}, links/tick {links}, '
          f'round_up {"on" if round_up else "off"}')
    print(f'add {cuts[1]} jobs at t=0: {t_add * ms:.0f} ms')
    print(f'all ticks: add+serve {t_serve.mean() * ms:.3f} + transfer '
          f'{t_xfer.mean() * ms:.3f} = {tot.mean() * ms:.3f} ms/tick '
          f'(p99 {np.percentile(tot, 99) * ms:.3f}, max {tot.max() * ms:.3f}); '
          f'{tot.sum():.2f} s over {ticks} ticks')
    if busy.any():
        print(f'{int(busy.sum())} ticks with jobs queued: add+serve '
              f'{t_serve[busy].mean() * ms:.3f} + transfer {t_xfer[busy].mean() * ms:.3f} '
              f'= {tot[busy].mean() * ms:.3f} ms/tick')
    print(f'jobs moved {moved} ({moved / ticks:.0f}/tick), completed {led.completed_count}, '
          f'queued {led.queued_count}, last completion tick {q.makespan()}; '
          f'check {t_check * ms:.0f} ms')
    if asked_work > 0:
        print(f'work moved / amounts asked (ticks with jobs queued): '
              f'{moved_work / asked_work:.3f}')
    print(f'peak RSS {rss:.0f} MiB')
    return float(tot.mean() * ms)


def _main(argv: list[str]) -> None:
    """``python bench/bench_jobs.py [n n_jobs ticks links spread seed] [--round-up MODE]``.

    MODE is ``off``, ``on`` or ``both`` (the default: one run each way, then both ms/tick).
    """
    mode = 'both'
    args = list(argv)
    for i, a in enumerate(args):
        if a.startswith('--round-up'):
            val = a.partition('=')[2] or (args[i + 1] if i + 1 < len(args) else '')
            del args[i:i + (1 if '=' in a else 2)]
            mode = val
            break
    if mode not in ('off', 'on', 'both'):
        raise SystemExit(f'--round-up: expected off, on or both, got {mode!r}')
    ints = [int(x) for x in args]
    res = {}
    for ru in ([False, True] if mode == 'both' else [mode == 'on']):
        res[ru] = _benchmark(*ints, round_up=ru)
        print()
    if len(res) == 2:
        print(f'ms/tick: round_up off {res[False]:.3f}, on {res[True]:.3f}')


if __name__ == '__main__':
    _main(sys.argv[1:])
