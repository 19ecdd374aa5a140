"""RunClock: every phase once, in order; late only when run well after it was due."""

from __future__ import annotations

import pytest

pytest.importorskip('rclpy')
from lb_consensus.nodes.common import RunClock  # noqa: E402

MS = 1_000_000


def test_phases_once_in_order_and_lateness():
    clock = RunClock(start_ns=1000 * MS, period_s=0.1, phases_per_tick=2)  # a phase: 50 ms
    assert clock.poll_period == pytest.approx(0.0125)
    assert list(clock.due(999 * MS)) == []
    assert list(clock.due(1001 * MS)) == [0]
    assert list(clock.due(1020 * MS)) == []
    assert list(clock.due(1052 * MS)) == [1]           # 2 ms after due: on time
    assert clock.missed == 0
    assert list(clock.due(1230 * MS)) == [2, 3, 4]     # phase 2 was due at 1100: 130 ms late
    # late = run more than 25 ms (a quarter tick) after due: phases 2, 3, 4 (due at 1100,
    # 1150, 1200; run at 1230)
    assert clock.missed == 3 and clock.max_late_ms == pytest.approx(130)
    assert list(clock.due(1260 * MS)) == [5]           # due at 1250: 10 ms, on time
    assert clock.missed == 3
    assert list(clock.due(1230 * MS)) == []


def test_offset_runs_a_quarter_tick_early():
    clock = RunClock(start_ns=0, period_s=1.0, phases_per_tick=1, offset_phases=-0.25)
    assert list(clock.due(int(0.76e9))) == [0, 1]       # tick 1 is due at 0.75 s
    assert clock.missed == 1                            # tick 0 was due at -0.25 s
