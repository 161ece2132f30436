"""The rho/phi/capacity schedule of Eq. 5 and how the store applies it."""

from __future__ import annotations

import numpy as np
import pytest

from ppod_ros.algo.replay import ReplayStore, Schedule
from ppod_ros.core.config import ReplayConfig
from ppod_ros.core.episode import Episode


def ep(value=0.0, ret=0.0, T=4) -> Episode:
    r = np.zeros(T)
    r[-1] = ret
    term = np.zeros(T, bool)
    term[-1] = True
    return Episode(
        obs=np.zeros((T + 1, 2), np.float32),
        actions=np.zeros((T, 1)),
        rewards=r,
        terminated=term,
        truncated=np.zeros(T, bool),
        logps=np.zeros(T),
        values=np.full(T + 1, float(value)),
        meta={},
    )


def test_eq5_one_step():
    s = Schedule(0.1, 0.3, 50, 1)
    assert s.on_success()
    assert s.rho == pytest.approx(0.1 + 0.3 / 50, abs=1e-15)
    assert s.phi == pytest.approx(0.3 - 0.3 / 50, abs=1e-15)
    assert (s.dv_capacity, s.dr_capacity, s.total_capacity, s.n_successes) == (49, 2, 51, 1)


def test_divides_by_dv_capacity_not_dr_capacity():
    # the authors' code used the D_R capacity (here 51) as the divisor
    s = Schedule(0.1, 0.3, 50, 51)
    s.on_success()
    assert s.rho == pytest.approx(0.1 + 0.3 / 50, abs=1e-15)
    assert s.rho != pytest.approx(0.1 + 0.3 / 51, abs=1e-9)


@pytest.mark.parametrize(
    "rho0,phi0,dv0,dr0", [(0.1, 0.3, 50, 1), (0.0, 0.5, 7, 3), (0.3, 0.0, 10, 41), (0.2, 0.8, 1, 0)]
)
def test_sequence_equals_closed_form_and_stops_at_clip(rho0, phi0, dv0, dr0):
    s = Schedule(rho0, phi0, dv0, dr0)
    total = s.total_capacity
    for n in range(1, dv0 + 20):
        changed = s.on_success()
        assert changed == (n <= dv0)
        c = s.after(n)
        assert s.rho == pytest.approx(c.rho, abs=1e-12) and s.phi == pytest.approx(c.phi, abs=1e-12)
        assert (
            (s.dv_capacity, s.dr_capacity, s.n_successes)
            == (c.dv_capacity, c.dr_capacity, c.n_successes)
            == (max(dv0 - n, 0), dr0 + min(n, dv0), n)
        )
        assert s.total_capacity == total
        assert s.phi >= 0.0 and s.rho <= rho0 + phi0 and s.dv_capacity >= 0 and s.dr_capacity >= 0
        assert s.rho + s.phi == pytest.approx(rho0 + phi0, abs=1e-12)
    # exactly at the clip: phi = 0, rho = rho0 + phi0 (no rounding residue)
    assert s.phi == 0.0 and s.rho == rho0 + phi0 and s.dv_capacity == 0
    assert s.after(dv0).phi == 0.0 and s.after(dv0).rho == rho0 + phi0
    assert s.after(0).rho == rho0 and s.after(0).phi == phi0


def test_closed_form_values():
    s = Schedule(0.1, 0.3, 50, 1)
    assert s.after(10).rho == pytest.approx(0.1 + 10 * 0.006) and s.after(10).phi == pytest.approx(0.3 - 10 * 0.006)
    assert s.after(25).dv_capacity == 25 and s.after(25).dr_capacity == 26
    assert s.after(1000).rho == pytest.approx(0.4) and s.after(1000).phi == 0.0


def test_validation_and_state_roundtrip():
    with pytest.raises(ValueError):
        Schedule(0.6, 0.6, 10, 1)
    with pytest.raises(ValueError):
        Schedule(0.1, 0.2, 0, 1)  # phi > 0 with no D_V
    with pytest.raises(ValueError):
        Schedule(0.1, 0.2, -1, 1)
    s = Schedule(0.0, 0.0, 0, 5)  # no D_V at all: successes change nothing
    assert not s.on_success() and (s.rho, s.phi, s.dr_capacity) == (0.0, 0.0, 5)
    s = Schedule(0.1, 0.3, 5, 1)
    for _ in range(3):
        s.on_success()
    r = Schedule.from_state(s.state_dict())
    assert r == s and r.after(5) == s.after(5)


def test_store_steps_schedule_once_per_success_only():
    st = ReplayStore(ReplayConfig(rho=0.1, phi=0.3, dv_capacity=4, dr_capacity=5), seed=0)
    assert (st.dv_capacity, st.dr_capacity, st.dr_max) == (4, 1, 5)  # |D_R| starts at |D| - |D_V|_0
    st.add_demo(ep(ret=1.0))
    assert st.n_successes == 0 and st.rho == 0.1  # a demonstration is not a success of the agent
    st.add_episode(ep(value=0.5))  # failure
    assert st.n_successes == 0 and st.phi == 0.3
    assert st.add_episode(ep(ret=1.0)) == "dr"
    assert st.n_successes == 1 and st.rho == pytest.approx(0.1 + 0.3 / 4) and st.dv_capacity == 3
    for k in range(2, 8):
        st.add_episode(ep(ret=1.0))
        ref = st.schedule.after(k)
        assert st.rho == pytest.approx(ref.rho, abs=1e-12) and st.dv_capacity == ref.dv_capacity
    assert st.phi == 0.0 and st.rho == pytest.approx(0.4) and st.dv_capacity == 0
    assert st.stats()["dv_size"] == 0 and st.stats()["dr_size"] == 5  # FIFO bound |D_R|_0


def test_capacity_shrink_evicts_lowest_priority():
    st = ReplayStore(ReplayConfig(rho=0.1, phi=0.3, dv_capacity=4, dr_capacity=5), seed=0)
    for v in (0.4, 0.1, 0.9, 0.2):
        assert st.add_episode(ep(value=v)) == "dv"
    assert sorted(st.dv_priorities()) == [0.1, 0.2, 0.4, 0.9]
    st.add_episode(ep(ret=1.0))
    assert sorted(st.dv_priorities()) == [0.2, 0.4, 0.9]
    st.add_episode(ep(ret=1.0))
    assert sorted(st.dv_priorities()) == [0.4, 0.9]
    st.add_episode(ep(ret=1.0))
    st.add_episode(ep(ret=1.0))
    assert st.dv_capacity == 0 and len(st.dv_priorities()) == 0
    assert st.counters["dv_evicted"] == 4
    # D_V is closed now: failures are not stored
    assert st.add_episode(ep(value=5.0)) == "ignored"
