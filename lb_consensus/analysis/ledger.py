"""The job ledger of a run: every job completed once, queued or in flight."""


from __future__ import annotations

import math
from typing import Any

import numpy as np

from lb_consensus.analysis.run import _last_rows, Run

__all__ = ['ledger']


# -- the ledger -----------------------------------------------------------------------------

def ledger(run: Run, *, max_listed: int = 50) -> dict[str, Any]:
    """The job ledger (jobs mode) or the work ledger (paper mode); ``balanced`` says all."""
    return _job_ledger(run, max_listed) if run.mode == 'jobs' else _work_ledger(run)


def _work_ledger(run: Run) -> dict[str, Any]:
    n = run.n
    last = _last_rows(run)
    ok = last >= 0
    cols = np.arange(n)
    li = np.where(ok, last, 0)
    q_last = np.where(ok, run.loads['queue_length'][li, cols], 0.0)
    done = np.where(ok, run.loads['work_completed'][li, cols], 0.0)
    stamp = np.where(ok, run.stamp_ns[li, cols], 0)
    initial = np.asarray(run.scenario.agents.initial_queue, dtype=float)
    jobs = run.arrived_jobs
    acks = run.arrival_acks
    arrived = np.zeros(n)
    if len(jobs['id']):
        # a batch counts when the agent applied it before its last LoadStamped
        A = run.arrivals
        ack_stamp = dict(zip(acks['batch_id'].tolist(), acks['stamp_ns'].tolist()))
        for b, tgt, row in zip(A['batch_id'].tolist(), A['target'].tolist(),
                               range(len(A['batch_id']))):
            s = ack_stamp.get(b)
            if s is not None and 0 <= tgt < n and s < stamp[tgt]:
                arrived[tgt] += float(A['job_complexity'][A['job_batch'] == row].sum())
    created = q_last + done - initial - arrived
    # the sum of the controls applied (LoadStamped of tick t carries the control of t - 1)
    ctrl = np.nan_to_num(run.loads['control'])
    steps = np.array([ctrl[1:last[i] + 1, i].sum() if last[i] > 0 else 0.0 for i in range(n)])
    return {
        'kind': 'work', 'mode': 'paper',
        'note': ('fluid (paper) mode: each agent changes its own queue by p_i u_i, so the '
                 'protocol creates or destroys work; created = queued + completed - initial '
                 '- arrived (clipping at 0 included)'),
        'initial_work': float(initial.sum()), 'arrived_work': float(arrived.sum()),
        'completed_work': float(done.sum()), 'queued_work': float(q_last.sum()),
        'created_work': float(created.sum()), 'sum_of_controls': float(steps.sum()),
        'clipped_work': float(created.sum() - steps.sum()),
        'per_agent_created': [float(v) for v in created],
        'balanced': True,  # work is not conserved by design; nothing to flag
        'problems': [],
    }


def _first_accepted_acks(run: Run) -> dict[str, np.ndarray]:
    """The first accepted ack of each (sender, transfer_id), and refused ones."""
    A = run.acks
    if not len(A['sender']):
        return {k: v[:0] for k, v in A.items()}
    acc = A['accepted'] == 1
    key = A['sender'] * (1 << 40) + A['transfer_id']
    order = np.lexsort((A['stamp_ns'], ~acc, key))
    k2 = key[order]
    first = np.r_[True, k2[1:] != k2[:-1]]
    sel = order[first]
    return {k: v[sel] for k, v in A.items()}


def _job_ledger(run: Run, max_listed: int) -> dict[str, Any]:
    jobs = run.arrived_jobs
    problems: list[str] = []
    jid = jobs['id']
    # job ids must be unique
    uid, cnt = np.unique(jid, return_counts=True)
    for j in uid[cnt > 1][:max_listed]:
        problems.append(f'job {int(j)}: arrived {int(cnt[uid == j][0])} times')
    index = {int(j): k for k, j in enumerate(jid.tolist())}
    J = len(jid)
    holder = jobs['agent'].copy()
    in_flight = np.full(J, -1, dtype=np.int64)   # transfer row while in flight
    completed = np.zeros(J, dtype=np.int64)
    completed_by = np.full(J, -1, dtype=np.int64)
    completed_tick = np.full(J, -1, dtype=np.int64)

    TR, TJ = run.transfers, run.transfer_jobs
    first = _first_accepted_acks(run)
    tkey = TR['sender'] * (1 << 40) + TR['transfer_id']
    akey = first['sender'] * (1 << 40) + first['transfer_id']
    ack_pos = {int(k): r for r, k in enumerate(akey.tolist())}
    tr_pos = {int(k): r for r, k in enumerate(tkey.tolist())}
    jobs_of: dict[int, list[int]] = {}
    for r, j in zip(TJ['transfer'].tolist(), TJ['id'].tolist()):
        jobs_of.setdefault(r, []).append(j)
    unknown_acks = [k for k in ack_pos if k not in tr_pos]
    for k in unknown_acks[:max_listed]:
        r = ack_pos[k]
        problems.append(f'transfer {int(first["transfer_id"][r])} of agent '
                        f'{int(first["sender"][r])}: acknowledged but not in the bag '
                        f'({int(first["job_count"][r])} jobs unknown)')

    # events: (tick, order, stamp, kind, row); order: send 0, accept 1, complete 2
    ev_tick, ev_ord, ev_stamp, ev_kind, ev_row = [], [], [], [], []
    if len(TR['sender']):
        ev_tick.append(TR['tick'])
        ev_ord.append(np.zeros(len(TR['sender']), dtype=np.int64))
        ev_stamp.append(TR['recv_ns'])
        ev_kind.append(np.zeros(len(TR['sender']), dtype=np.int64))
        ev_row.append(np.arange(len(TR['sender'])))
    # an acceptance happens after its transfer was sent, whatever the receiver's tick says
    # (a late receiver's tick lags the sender's)
    sent_tick = np.array([TR['tick'][tr_pos[k]] if k in tr_pos else -1
                          for k in akey.tolist()], dtype=np.int64)
    acc_tick = np.maximum(first['tick'], sent_tick) if len(first['sender']) else first['tick']
    if len(first['sender']):
        m = len(first['sender'])
        ev_tick.append(acc_tick)
        ev_ord.append(np.ones(m, dtype=np.int64))
        ev_stamp.append(first['stamp_ns'])
        ev_kind.append(np.ones(m, dtype=np.int64))
        ev_row.append(np.arange(m))
    C = run.completions
    if len(C['id']):
        m = len(C['id'])
        ev_tick.append(C['tick'])
        ev_ord.append(np.full(m, 2, dtype=np.int64))
        ev_stamp.append(C['stamp_ns'])
        ev_kind.append(np.full(m, 2, dtype=np.int64))
        ev_row.append(np.arange(m))
    listed = {'double_completion': [], 'wrong_agent': [], 'lost': [], 'from_nowhere': [],
              'moved_by_non_holder': []}
    counts = dict.fromkeys(listed, 0)

    def note(kind: str, text: str) -> None:
        counts[kind] += 1
        if len(listed[kind]) < max_listed:
            listed[kind].append(text)

    if ev_tick:
        tick_a = np.concatenate(ev_tick)
        ord_a = np.concatenate(ev_ord)
        order = np.lexsort((np.concatenate(ev_stamp), ord_a, tick_a))
        kind_a = np.concatenate(ev_kind)[order]
        row_a = np.concatenate(ev_row)[order]
        tick_s = tick_a[order]
        tr_recv = TR['receiver']
        tr_send = TR['sender']
        done_acks: set[int] = set()

        def accept(row: int) -> None:
            done_acks.add(row)
            r = tr_pos.get(int(akey[row]))
            for j in jobs_of.get(r, ()) if r is not None else ():
                k = index.get(j)
                if k is not None:
                    holder[k] = int(tr_recv[r])
                    in_flight[k] = -1

        # (job, receiver) -> its accepted transfers: an agent that took a job in and sent
        # it on (or completed it) within one tick, or whose tick lags, has events in an
        # order the ticks do not show; its acceptance comes first
        accepted_into: dict[tuple[int, int], list[int]] = {}
        for row in np.flatnonzero(first['accepted'] == 1).tolist():
            r = tr_pos.get(int(akey[row]))
            for j in jobs_of.get(r, ()) if r is not None else ():
                accepted_into.setdefault((j, int(tr_recv[r])), []).append(row)

        def early(j: int, agent: int) -> None:
            for row in accepted_into.get((j, agent), ()):
                if row not in done_acks:
                    accept(row)
                    return
        for kind, row, t in zip(kind_a.tolist(), row_a.tolist(), tick_s.tolist()):
            if kind == 0:      # a transfer sent: its jobs leave the sender's queue
                s = int(tr_send[row])
                for j in jobs_of.get(row, ()):
                    k = index.get(j)
                    if k is None:
                        note('from_nowhere', f'job {j}: in transfer {int(TR["transfer_id"][row])}'
                             f' of agent {s} at tick {t}, but it never arrived')
                        continue
                    if holder[k] != s:
                        early(j, s)
                    if holder[k] != s or completed[k]:
                        note('moved_by_non_holder',
                             f'job {j}: sent by agent {s} at tick {t}, held by agent '
                             f'{int(holder[k])}' + (' (already completed)' if completed[k]
                                                    else ''))
                    in_flight[k] = row
            elif kind == 1:    # the first accepted ack: the jobs are in the receiver's queue
                if row not in done_acks:
                    accept(row)
            else:              # a completion
                a, j = int(C['agent'][row]), int(C['id'][row])
                k = index.get(j)
                if k is None:
                    note('from_nowhere', f'job {j}: completed by agent {a} at tick {t}, but '
                         'it never arrived')
                    continue
                if holder[k] != a or in_flight[k] >= 0:
                    early(j, a)
                completed[k] += 1
                if completed[k] > 1:
                    note('double_completion', f'job {j}: completed again by agent {a} at tick '
                         f'{t} (first by agent {int(completed_by[k])} at tick '
                         f'{int(completed_tick[k])})')
                    continue
                if holder[k] != a or in_flight[k] >= 0:
                    note('wrong_agent', f'job {j}: completed by agent {a} at tick {t}, but '
                         f'held by agent {int(holder[k])}'
                         + (' (in flight)' if in_flight[k] >= 0 else ''))
                completed_by[k], completed_tick[k] = a, t
    # refused transfers: the jobs go back to the sender
    refused = np.zeros(0, dtype=np.int64)
    if len(first['sender']):
        refused = np.flatnonzero(first['accepted'] == 0)
        for row in refused.tolist():
            r = tr_pos.get(int(akey[row]))
            for j in jobs_of.get(r, ()) if r is not None else ():
                k = index.get(j)
                if k is not None and in_flight[k] == r:
                    in_flight[k] = -1

    # per agent: reconstructed against the last LoadStamped
    per_agent = _cross_check(run, jobs, index, first, akey, tr_pos, jobs_of)
    gaps = _missing_messages(run, first)
    incomplete = bool(gaps['missing_transfers'] or gaps['missing_batches'])
    if incomplete:
        problems.insert(0, gaps['text'])
    why = ' (the bag is incomplete: probably moved by a transfer missing from it)' \
        if incomplete else ''
    queued_end = (completed == 0) & (in_flight < 0)
    # an agent that stopped publishing before the end (killed) may have reported, in its
    # last LoadStamped, jobs it applied but never committed nor acknowledged (their senders
    # still hold them): its last report is not checked against the bag
    stopped = {a['agent'] for a in per_agent if a['tick'] is not None
               and a['tick'] < run.ticks - 1}
    unverified = [f'agent {a["agent"]}: stopped at tick {a["tick"]} (of {run.ticks}); its '
                  f'last report ({a["reported_queued"]} jobs queued) is not checked, the bag '
                  f'gives {a["reconstructed_queued"]}' for a in per_agent
                  if a['agent'] in stopped and not a['ok']]
    checked = [a for a in per_agent if a['agent'] not in stopped]
    for a in checked:
        short = a['reconstructed_queued'] - a['reported_queued']
        if a['reported_queued'] is None or short <= 0:
            continue
        # lost: the agent reports fewer jobs than the bag gives it; the candidates are the
        # jobs it holds at the end that FIFO would have served first (arrived earliest)
        cand = np.flatnonzero(queued_end & (holder == a['agent']))
        cand = cand[np.argsort(jobs['tick'][cand], kind='stable')][:short]
        for k in cand.tolist():
            note('lost', f'job {int(jid[k])}: arrived at agent {int(jobs["agent"][k])} at '
                 f'tick {int(jobs["tick"][k])}, held by agent {a["agent"]}, neither completed '
                 f'nor in flight nor in its queue (agent {a["agent"]} reports '
                 f'{a["reported_queued"]} jobs queued, the bag gives '
                 f'{a["reconstructed_queued"]}){why}')
    for a in checked:
        extra = a['reported_queued'] - a['reconstructed_queued'] \
            if a['reported_queued'] is not None else 0
        if extra > 0:
            note('from_nowhere', f'agent {a["agent"]}: reports {a["reported_queued"]} jobs '
                 f'queued at tick {a["tick"]}, the bag accounts for '
                 f'{a["reconstructed_queued"]} ({extra} from nowhere)')
    pend_bad = [a for a in checked if not a['pending_ok']]
    for a in pend_bad:
        problems.append(f'agent {a["agent"]}: reports {a["reported_pending"]} transfers pending '
                        f'at tick {a["tick"]}, the bag gives {a["pending_low"]}..'
                        f'{a["pending_high"]}')
    status = {
        'arrived': J, 'initial': int(jobs['initial'].sum()),
        'new': int((~jobs['initial']).sum()),
        'completed': int((completed > 0).sum()),
        'in_flight': int(((completed == 0) & (in_flight >= 0)).sum()),
        'queued': int(queued_end.sum()) - counts['lost'],
    }
    status['accounted'] = status['completed'] + status['in_flight'] + status['queued'] \
        + counts['lost']
    balanced = not any(counts.values()) and not problems
    return {
        'kind': 'jobs', 'mode': 'jobs', 'balanced': bool(balanced), 'status': status,
        'bag_complete': not (gaps['missing_transfers'] or gaps['missing_batches']
                             or len(jobs['acks_inferred'])),
        'arrival_acks_inferred': int(len(jobs['acks_inferred'])),
        'unverified': unverified,
        # per agent at the end of the bag: jobs it holds queued, and in its pending transfers
        'held_at_end': [{'agent': i, 'queued': int((queued_end & (holder == i)).sum()),
                         'in_flight_from': int(((completed == 0) & (in_flight >= 0)
                                                & (holder == i)).sum())}
                        for i in range(run.n)],
        'missing': gaps,
        'counts': counts, 'listed': listed, 'problems': problems, 'per_agent': per_agent,
        'transfers': {'sent': int(len(TR['sender'])),
                      'copies': int(TR['copies'].sum()) if len(TR['copies']) else 0,
                      'accepted': int((first['accepted'] == 1).sum()),
                      'refused': int(len(refused)),
                      'acks_total': int(len(run.acks['sender'])),
                      'jobs_moved': int(sum(len(jobs_of.get(tr_pos.get(int(k), -1), ()))
                                            for k in akey[first['accepted'] == 1].tolist()))},
        'arrival_batches': {'sent': int(len(run.arrivals['batch_id'])),
                            'acked': int(len(np.unique(run.arrival_acks['batch_id']))),
                            'unacked': int(len(np.setdiff1d(run.arrivals['batch_id'],
                                                            run.arrival_acks['batch_id'])))},
    }


def _ranges(ids: list[int]) -> str:
    out, k = [], 0
    while k < len(ids):
        j = k
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        out.append(f'{ids[k]}' if j == k else f'{ids[k]}-{ids[j]}')
        k = j + 1
    return ','.join(out)


def _missing_messages(run: Run, first: dict[str, np.ndarray]) -> dict[str, Any]:
    """JobTransfer and JobArrivals missing from the bag (ids are 0, 1, .. per sender / run)."""
    TR = run.transfers
    parts, total = [], 0
    for s in sorted(set(TR['sender'].tolist()) | set(first['sender'].tolist())):
        have = set(TR['transfer_id'][TR['sender'] == s].tolist())
        acked = set(first['transfer_id'][first['sender'] == s].tolist())
        top = max(have | acked)
        miss = sorted(set(range(top + 1)) - have)
        if miss:
            total += len(miss)
            parts.append(f'agent {s}: ids {_ranges(miss)}')
    A = run.arrivals
    have_b = set(A['batch_id'].tolist())
    all_b = have_b | set(run.arrival_acks['batch_id'].tolist())
    miss_b = sorted(set(range(max(all_b) + 1)) - have_b) if all_b else []
    text = ''
    if total or miss_b:
        text = ('the bag is incomplete (the recorder missed messages, e.g. the first ones on a '
                'topic whose publisher appeared after it subscribed): '
                + (f'{total} JobTransfer missing ({"; ".join(parts[:8])})' if total else '')
                + ('; ' if total and miss_b else '')
                + (f'{len(miss_b)} JobArrivals batches missing (ids {_ranges(miss_b)[:200]})'
                   if miss_b else '')
                + '; the job-by-job findings below follow from the missing messages')
    return {'missing_transfers': total, 'missing_batches': len(miss_b),
            'transfers_by_sender': parts, 'batch_ids': miss_b[:1000], 'text': text}


def _cross_check(run: Run, jobs: dict[str, np.ndarray], index: dict[int, int],
                 first: dict[str, np.ndarray], akey: np.ndarray, tr_pos: dict[int, int],
                 jobs_of: dict[int, list[int]]) -> list[dict[str, Any]]:
    """Per agent: jobs queued and transfers pending rebuilt from the bag at its last LoadStamped.

    Every term is an event of the agent itself, before its LoadStamped (its tick or, for
    acks it sent, its own clock), so the count is exact; the pending count is bounded by
    the acks stamped before / after (the sender hears an ack after it is stamped).
    """
    n = run.n
    last = _last_rows(run)
    out = []
    TR = run.transfers
    C = run.completions
    arr_acks = run.arrival_acks
    A = run.arrivals
    batch_size = np.bincount(A['job_batch'], minlength=len(A['batch_id'])) \
        if len(A['batch_id']) else np.zeros(0, dtype=np.int64)
    batch_row = {int(b): r for r, b in enumerate(A['batch_id'].tolist())}
    init = jobs['initial']
    for i in range(n):
        t = int(last[i])
        if t < 0:
            out.append({'agent': i, 'tick': None, 'reported_queued': None,
                        'reconstructed_queued': 0, 'reported_pending': None,
                        'pending_low': 0, 'pending_high': 0, 'pending_ok': True, 'ok': False})
            continue
        stamp = int(run.stamp_ns[t, i])
        q = int(np.sum(init & (jobs['agent'] == i)))
        # arrival batches applied before the LoadStamped (first ack of each batch)
        sel = (arr_acks['agent'] == i) & (arr_acks['stamp_ns'] < stamp)
        for b in np.unique(arr_acks['batch_id'][sel]).tolist():
            r = batch_row.get(b)
            if r is not None:
                q += int(batch_size[r])
        # batches applied whose ack the bag misses: by their tick
        for r in jobs['acks_inferred'].tolist():
            if int(A['target'][r]) == i and int(A['tick'][r]) <= t:
                q += int(batch_size[r])
        # transfers received (first accepted ack by i, stamped before)
        recv = (first['receiver'] == i) & (first['accepted'] == 1) & \
            (first['stamp_ns'] < stamp)
        for k in akey[recv].tolist():
            r = tr_pos.get(int(k))
            q += len(jobs_of.get(r, ())) if r is not None else int(
                first['job_count'][akey == k][0])
        # transfers sent in ticks < t leave the queue (a refused one comes back)
        sent = np.flatnonzero((TR['sender'] == i) & (TR['tick'] < t))
        q -= sum(len(jobs_of.get(r, ())) for r in sent.tolist())
        acked_before = set()
        acked_after = set()
        for r in sent.tolist():
            k = int(TR['sender'][r]) * (1 << 40) + int(TR['transfer_id'][r])
            hit = np.flatnonzero(akey == k)
            if hit.size:
                a = hit[0]
                if first['stamp_ns'][a] < stamp:
                    acked_before.add(r)
                    if first['accepted'][a] == 0:
                        q += len(jobs_of.get(r, ()))
                else:
                    acked_after.add(r)
        q -= int(np.sum((C['agent'] == i) & (C['tick'] < t)))
        unacked = len(sent) - len(acked_before) - len(acked_after)
        low = unacked + len(acked_after)
        high = low + len(acked_before)
        rq = run.loads['jobs_queued'][t, i]
        rp = run.loads['transfers_pending'][t, i]
        rep_q = int(rq) if not math.isnan(rq) else None
        rep_p = int(rp) if not math.isnan(rp) else None
        pend_ok = rep_p is None or low <= rep_p <= high
        out.append({'agent': i, 'tick': t, 'reported_queued': rep_q,
                    'reconstructed_queued': int(q), 'reported_pending': rep_p,
                    'pending_low': int(low), 'pending_high': int(high),
                    'pending_ok': bool(pend_ok), 'ok': bool(rep_q == q and pend_ok)})
    return out
