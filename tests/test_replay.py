"""ReplayStore (D_R, D_V, sampling, persistence) and EpisodeScheduler."""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest

from ppod_ros.algo.replay import (
    PRIORITY_EPS,
    EpisodeScheduler,
    ReplayStore,
    ReplayStoreError,
    episode_priority,
    sampling_probabilities,
)
from ppod_ros.core.config import ReplayConfig
from ppod_ros.core.episode import Episode
from ppod_ros.io.bags import EpisodeFileError


def ep(value=0.0, ret=0.0, T=4, tag=None, values=None) -> Episode:
    r = np.zeros(T)
    r[-1] = ret
    term = np.zeros(T, bool)
    term[-1] = True
    vals = np.full(T + 1, float(value)) if values is None else np.asarray(values, dtype=np.float64)
    rng = np.random.default_rng(zlib.crc32(repr((value, ret, tag)).encode()))
    return Episode(
        obs=rng.normal(size=(T + 1, 3)).astype(np.float32),
        actions=rng.integers(0, 4, (T, 1)).astype(float),
        rewards=r,
        terminated=term,
        truncated=np.zeros(T, bool),
        logps=rng.normal(size=T),
        values=vals,
        meta={"task": "unit", "tag": tag},
    )


def binom_ok(count, n, p, sigmas=5.0):
    sd = math.sqrt(n * p * (1 - p))
    return abs(count - n * p) <= sigmas * sd + 1e-9


# --- priorities -------------------------------------------------------------------------------
def test_priority_is_max_value_ignoring_nan():
    assert episode_priority([0.1, np.nan, 0.7, -2.0]) == 0.7
    assert episode_priority([np.nan, np.nan]) == -math.inf
    assert episode_priority([]) == -math.inf


def test_priority_leaves_out_the_value_of_a_terminal_state(tmp_path):
    """V(s_T) of a terminal s_T is never a training target (GAE bootstraps 0 there): it does not rank
    a failure; after a time-limit cut it is the critic's estimate of what was left, and counts."""
    assert episode_priority([0.1, 0.3, 0.9], terminal=True) == 0.3
    assert episode_priority([0.1, 0.3, 0.9], terminal=False) == 0.9
    assert episode_priority([0.9], terminal=True) == -math.inf  # no state the agent acted in
    crashed = ep(values=[0.1, 0.2, 0.1, 0.2, 5.0])  # the crash state's guess is 5.0
    cut = ep(values=[0.1, 0.2, 0.1, 0.2, 0.6])
    cut.terminated[:] = False
    cut.truncated[-1] = True
    assert crashed.ends_terminal and not cut.ends_terminal
    st = ReplayStore(ReplayConfig(rho=0.0, phi=0.5, dv_capacity=1, dr_capacity=2), seed=0)
    assert st.add_episode(crashed) == "dv" and st.dv_priorities().tolist() == [0.2]
    assert st.add_episode(cut) == "dv" and st.dv_priorities().tolist() == [0.6]  # 0.6 > 0.2 replaces it
    st.refresh_values(st.dv_ids()[0], np.full(5, 0.1))
    assert st.dv_priorities()[0] == pytest.approx(0.1)
    crash_store = ReplayStore(ReplayConfig(rho=0.0, phi=0.5, dv_capacity=1, dr_capacity=2), seed=0)
    crash_store.add_episode(ep(values=[0.1, 0.2, 0.1, 0.2, 5.0]))
    crash_store.refresh_values(crash_store.dv_ids()[0], np.array([np.nan, np.nan, 0.4, np.nan, 7.0]))
    assert crash_store.dv_priorities()[0] == pytest.approx(0.4)  # the refreshed V(s_T) is left out too
    crash_store.save(tmp_path / "replay")
    back = ReplayStore.load(tmp_path / "replay", ReplayConfig(rho=0.0, phi=0.5, dv_capacity=1, dr_capacity=2))
    assert back.dv_priorities()[0] == pytest.approx(0.4)  # and so it is when the store is loaded


def test_probabilities_single_and_equal_entries_are_uniform():
    for shift in ("nonneg", "min"):
        assert sampling_probabilities([3.0], 10, shift=shift).tolist() == [1.0]
        assert np.allclose(sampling_probabilities([0.2] * 4, 10, shift=shift), 0.25)
        assert np.allclose(sampling_probabilities([-0.5] * 3, 10, shift=shift), 1 / 3)
        assert np.allclose(sampling_probabilities([-math.inf] * 2, 10, shift=shift), 0.5)


def test_probabilities_are_q_to_the_alpha():
    p = np.array([0.3, 0.5, 0.1, 0.45])
    # nonneg: priorities already >= 0, so P = p^alpha / sum p^alpha (the paper's formula)
    q = p + PRIORITY_EPS
    assert np.allclose(sampling_probabilities(p, 10), q**10 / np.sum(q**10), rtol=1e-9)
    # min: shifted by the minimum
    q = p - p.min() + PRIORITY_EPS
    assert np.allclose(sampling_probabilities(p, 10, shift="min"), q**10 / np.sum(q**10), rtol=1e-9)
    # negative priorities are shifted up in both modes
    pn = p - 1.0
    q = pn - pn.min() + PRIORITY_EPS
    for shift in ("nonneg", "min"):
        assert np.allclose(sampling_probabilities(pn, 10, shift=shift), q**10 / np.sum(q**10), rtol=1e-9)
    # an entry without values counts as the lowest possible
    P = sampling_probabilities([0.5, -math.inf, 0.2], 10)
    assert P[1] < 1e-40 and P[0] > P[2] > P[1]
    # alpha = 10 cannot overflow in log space
    assert np.isfinite(sampling_probabilities([1e6, 2e6], 10)).all()


def make_dv_store(priorities, shift="nonneg", seed=0):
    st = ReplayStore(
        ReplayConfig(
            rho=0.0, phi=1.0, dv_capacity=len(priorities), dr_capacity=len(priorities) + 1, priority_shift=shift
        ),
        seed=seed,
    )
    for i, v in enumerate(priorities):
        assert st.add_episode(ep(value=v, tag=i)) == "dv"
    return st


@pytest.mark.parametrize("shift", ["nonneg", "min"])
def test_dv_sampling_distribution_matches_and_alpha_is_an_exponent(shift):
    pri = [0.50, 0.62, 0.70, 0.58, 0.66, 0.41]
    st = make_dv_store(pri, shift=shift)
    ids = st.dv_ids()
    p = np.array(pri)
    m = min(p.min(), 0.0) if shift == "nonneg" else p.min()
    q = p - m + PRIORITY_EPS
    expected = q**10 / np.sum(q**10)
    assert np.allclose(st.dv_probabilities(), expected, rtol=1e-9)
    n = 40_000
    rng = np.random.default_rng(123)
    counts = np.zeros(len(pri))
    for _ in range(n):
        idx, e = st.sample_dv(rng)
        counts[ids.index(idx)] += 1
    freq = counts / n
    # chi-square over the cells with a non-negligible expectation (dof <= 5; 99.9% quantile 20.5)
    mask = expected * n >= 5
    chi2 = np.sum((counts[mask] - n * expected[mask]) ** 2 / (n * expected[mask]))
    assert chi2 < 20.5 + 5
    assert np.max(np.abs(freq - expected)) < 0.01
    # ... and it is NOT uniform, nor the alpha-as-a-factor distribution of the authors' code
    uniform = np.full(len(pri), 1 / len(pri))
    shifted = np.abs(p.min()) + p  # authors: ps = |min| + p; P = 10 ps / sum(10 ps) = ps / sum(ps)
    as_factor = shifted / shifted.sum()
    assert np.max(np.abs(freq - uniform)) > 0.1
    assert np.max(np.abs(freq - as_factor)) > 0.1


def test_sampling_returns_stable_ids():
    st = make_dv_store([0.1, 0.2])
    idx, e = st.sample_dv(np.random.default_rng(0))
    assert st.get(idx) is e


# --- sources ------------------------------------------------------------------------------------
@pytest.mark.parametrize("rho,phi", [(0.1, 0.3), (0.5, 0.0), (0.0, 0.0), (0.25, 0.75)])
def test_source_frequencies(rho, phi):
    st = ReplayStore(ReplayConfig(rho=rho, phi=phi, dv_capacity=5, dr_capacity=6), seed=1)
    st.add_demo(ep(ret=1.0))
    if phi > 0:
        st.add_episode(ep(value=0.3))
    sched = EpisodeScheduler(st, num_slots=4, seed=7)
    n = 20_000
    for i in range(n):
        sched.choose(i % 4)
    tot = sched.totals()
    assert sum(tot.values()) == n
    for src, p in (("dr", rho), ("dv", phi), ("live", 1 - rho - phi)):
        assert binom_ok(tot[src], n, p), (src, tot[src], n * p)
    assert all(sum(c.values()) == n // 4 for c in sched.counts)


def test_empty_buffers_give_their_probability_to_live():
    st = ReplayStore(ReplayConfig(rho=0.2, phi=0.3, dv_capacity=5, dr_capacity=6), seed=3)
    assert st.source_probabilities() == {"dr": 0.0, "dv": 0.0, "live": 1.0}
    rng = np.random.default_rng(0)
    assert {st.sample_source(rng) for _ in range(500)} == {"live"}
    st.add_demo(ep(ret=1.0))
    n = 20_000
    draws = [st.sample_source(rng) for _ in range(n)]
    assert draws.count("dv") == 0 and binom_ok(draws.count("dr"), n, 0.2)
    with pytest.raises(LookupError):
        st.sample_dv(rng)


def test_sample_dr_is_uniform():
    st = ReplayStore(ReplayConfig(rho=1.0, phi=0.0, dv_capacity=0, dr_capacity=10), seed=0)
    for i in range(5):
        st.add_demo(ep(ret=1.0, tag=i))
    ids = st.dr_ids()
    rng = np.random.default_rng(5)
    n = 20_000
    counts = np.zeros(5)
    for _ in range(n):
        counts[ids.index(st.sample_dr(rng)[0])] += 1
    assert all(binom_ok(c, n, 0.2) for c in counts)


# --- D_R ----------------------------------------------------------------------------------------
def test_dr_fifo_protects_demos():
    st = ReplayStore(ReplayConfig(rho=0.5, phi=0.0, dv_capacity=0, dr_capacity=4), seed=0)
    d1, d2 = st.add_demo(ep(ret=1.0, tag="d1")), st.add_demo(ep(ret=1.0, tag="d2"))
    for i in range(5):
        st.add_episode(ep(ret=1.0, tag=f"s{i}"))
    tags = [e.meta["tag"] for e in st.dr_episodes()]
    assert tags == ["d1", "d2", "s3", "s4"]
    assert st.is_demo(d1) and st.is_demo(d2) and len(st.demos()) == 2
    assert st.counters["dr_evicted"] == 3
    # live successes are marked as such
    assert all(e.meta["success"] for e in st.dr_episodes()[2:])


def test_dr_fifo_unprotected():
    st = ReplayStore(ReplayConfig(rho=0.5, phi=0.0, dv_capacity=0, dr_capacity=3, protect_demos=False), seed=0)
    st.add_demo(ep(ret=1.0, tag="d1"))
    for i in range(3):
        st.add_episode(ep(ret=1.0, tag=f"s{i}"))
    assert [e.meta["tag"] for e in st.dr_episodes()] == ["s0", "s1", "s2"]
    assert st.demos() == []


def test_dr_always_keeps_the_newest_success():
    st = ReplayStore(ReplayConfig(rho=0.5, phi=0.0, dv_capacity=0, dr_capacity=2), seed=0)
    for i in range(3):
        st.add_demo(ep(ret=1.0, tag=f"d{i}"))
    st.add_episode(ep(ret=1.0, tag="s0"))
    st.add_episode(ep(ret=1.0, tag="s1"))
    assert [e.meta["tag"] for e in st.dr_episodes()] == ["d0", "d1", "d2", "s1"]


def test_success_threshold_routes():
    st = ReplayStore(ReplayConfig(rho=0.1, phi=0.3, dv_capacity=3, dr_capacity=4, success_threshold=0.5), seed=0)
    assert st.add_episode(ep(ret=0.5)) == "dv"  # not > threshold
    assert st.add_episode(ep(ret=0.51)) == "dr"


# --- D_V ----------------------------------------------------------------------------------------
def test_dv_admission_and_replacement():
    st = ReplayStore(ReplayConfig(rho=0.0, phi=0.5, dv_capacity=3, dr_capacity=4), seed=0)
    for v in (0.3, 0.1, 0.5):
        assert st.add_episode(ep(value=v, tag=v)) == "dv"
    assert st.add_episode(ep(value=0.05, tag="low")) == "rejected"  # lower than the lowest
    assert st.add_episode(ep(value=0.1, tag="tie")) == "rejected"  # equal is not higher
    assert st.add_episode(ep(value=0.2, tag="mid")) == "dv"  # replaces 0.1
    assert sorted(st.dv_priorities()) == [0.2, 0.3, 0.5]
    assert st.add_episode(ep(value=0.4, tag="x")) == "dv"  # replaces 0.2
    assert [e.meta["tag"] for e in st.dv_episodes()] == [0.3, 0.5, "x"]
    assert st.add_episode(ep(values=[np.nan] * 5, tag="novalues")) == "rejected"
    st2 = ReplayStore(ReplayConfig(rho=0.0, phi=0.5, dv_capacity=2, dr_capacity=3), seed=0)
    assert st2.add_episode(ep(values=[np.nan] * 5)) == "dv"  # room: enters with the lowest priority
    assert st2.add_episode(ep(value=-3.0)) == "dv"
    assert st2.add_episode(ep(value=-2.0, tag="in")) == "dv"  # replaces the no-value entry first
    assert sorted(st2.dv_priorities()) == [-3.0, -2.0]


def test_dv_eviction_ties_go_oldest_first():
    st = ReplayStore(ReplayConfig(rho=0.0, phi=0.5, dv_capacity=3, dr_capacity=4), seed=0)
    for tag in ("a", "b", "c"):
        st.add_episode(ep(value=0.2, tag=tag))
    st.add_episode(ep(value=0.3, tag="d"))
    assert [e.meta["tag"] for e in st.dv_episodes()] == ["b", "c", "d"]


def test_dv_closed_while_phi_is_zero():
    st = ReplayStore(ReplayConfig(rho=0.3, phi=0.0, dv_capacity=50, dr_capacity=51), seed=0)
    assert st.add_episode(ep(value=1.0)) == "ignored" and st.stats()["dv_size"] == 0


def test_value_refresh_changes_priority_and_sampling():
    st = make_dv_store([0.2, 0.6, 0.3])
    ids = st.dv_ids()
    before = st.dv_probabilities().copy()
    assert np.argmax(before) == 1
    new = np.full(5, np.nan)
    new[2] = 0.9  # the replay saw a much higher value in one state
    assert st.refresh_values(ids[0], new)
    assert st.dv_priorities()[0] == 0.9 and np.argmax(st.dv_probabilities()) == 0
    assert st.get(ids[0]).values[2] == 0.9 and st.get(ids[0]).values[0] == 0.2  # NaN kept the old value
    assert st.refresh_values(ids[0], np.full(5, 0.1))  # a lower critic lowers it again
    assert st.dv_priorities()[0] == pytest.approx(0.1)
    with pytest.raises(ValueError):
        st.refresh_values(ids[0], np.zeros(9))


def test_refresh_of_a_replaced_entry_is_dropped():
    st = ReplayStore(ReplayConfig(rho=0.0, phi=0.5, dv_capacity=1, dr_capacity=2), seed=0)
    st.add_episode(ep(value=0.1))
    idx, old = st.sample_dv(np.random.default_rng(0))
    st.add_episode(ep(value=0.5))  # replaces it while it is being replayed
    assert not st.refresh_values(idx, np.full(5, 2.0), episode=old)
    idx2, cur = st.sample_dv(np.random.default_rng(0))
    assert not st.refresh_values(idx2, np.full(5, 2.0), episode=old)  # wrong episode object
    assert st.refresh_values(idx2, np.full(5, 2.0), episode=cur)
    st.add_demo(ep(ret=1.0))
    assert not st.refresh_values(st.dr_ids()[0], np.full(5, 2.0))  # not a D_V entry
    off = ReplayStore(ReplayConfig(rho=0.0, phi=0.5, dv_capacity=1, dr_capacity=2, refresh_values=False), seed=0)
    off.add_episode(ep(value=0.1))
    assert not off.refresh_values(off.dv_ids()[0], np.full(5, 2.0))


def test_stats_keys():
    st = ReplayStore(ReplayConfig(rho=0.1, phi=0.3), seed=0)
    s = st.stats()
    for k in ("rho", "phi", "dr_size", "dv_size", "dr_capacity", "dv_capacity", "n_successes"):
        assert k in s
    assert (s["dv_capacity"], s["dr_capacity"], s["dr_max"]) == (50, 1, 51)  # paper defaults


# --- persistence --------------------------------------------------------------------------------
def filled_store(seed=0):
    st = ReplayStore(ReplayConfig(rho=0.2, phi=0.4, dv_capacity=4, dr_capacity=5), seed=seed)
    st.add_demo(ep(ret=1.0, tag="demo"))
    for i, v in enumerate((0.3, 0.7, 0.1, 0.5, 0.6)):
        st.add_episode(ep(value=v, tag=f"f{i}"))
    st.add_episode(ep(ret=1.0, tag="s0"))
    st.refresh_values(st.dv_ids()[0], np.full(5, 0.65))
    for _ in range(3):
        st.sample_source()
    return st


def draws(st, n=50):
    out = []
    for _ in range(n):
        src = st.sample_source()
        out.append(src)
        if src == "dr":
            out.append(st.sample_dr()[0])
        elif src == "dv":
            out.append(st.sample_dv()[0])
    return out


def same_episodes(a: list[Episode], b: list[Episode]):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        for f in ("obs", "actions", "rewards", "terminated", "truncated", "logps", "values"):
            assert np.array_equal(getattr(x, f), getattr(y, f), equal_nan=True), f
        assert x.meta == y.meta


def test_save_load_roundtrip(tmp_path):
    st = filled_store()
    st.save(tmp_path / "replay", extra={"note": "hi"})
    back = ReplayStore.load(tmp_path / "replay", ReplayConfig(rho=0.2, phi=0.4, dv_capacity=4, dr_capacity=5))
    assert back.stats() == st.stats()
    assert back.schedule == st.schedule and back.extra == {"note": "hi"}
    assert back.dr_ids() == st.dr_ids() and back.dv_ids() == st.dv_ids()
    assert [back.is_demo(i) for i in back.dr_ids()] == [st.is_demo(i) for i in st.dr_ids()]
    same_episodes(back.dr_episodes(), st.dr_episodes())
    same_episodes(back.dv_episodes(), st.dv_episodes())
    assert np.array_equal(back.dv_probabilities(), st.dv_probabilities())
    assert draws(back) == draws(st)  # identical next samples: the RNG state was restored
    # and both evolve identically afterwards
    for s in (st, back):
        s.add_episode(ep(value=0.9, tag="new"))
        s.add_episode(ep(ret=1.0, tag="s1"))
    assert back.stats() == st.stats() and back.dv_ids() == st.dv_ids()


def test_save_is_incremental_and_cleans_up(tmp_path, monkeypatch):
    import ppod_ros.algo.replay.persistence as replay  # where the bags are written

    st = filled_store()
    d = tmp_path / "r"
    calls = []
    real = replay.write_episode
    monkeypatch.setattr(replay, "write_episode", lambda *a, **k: (calls.append(a[0].name), real(*a, **k))[1])
    st.save(d)
    n_first = len(calls)
    assert n_first == len(st)
    st.save(d)
    assert len(calls) == n_first  # nothing new: nothing written
    st.add_episode(ep(value=0.95, tag="new"))  # replaces the lowest D_V entry
    st.refresh_values(st.dv_ids()[1], np.full(5, 0.99))  # a new value revision
    st.save(d)
    assert len(calls) == n_first + 2
    bags = sorted(p.name for p in (d / "episodes").iterdir())
    assert len(bags) == len(st)  # the evicted entry's and the superseded revision's bags are gone
    # leftovers of an interrupted write are removed, foreign files are left alone
    (d / "episodes" / ".ep00000099_r0000.mcap.tmp-dead").mkdir()
    (d / "episodes" / "README.txt").write_text("mine")
    st.save(d)
    names = {p.name for p in (d / "episodes").iterdir()}
    assert ".ep00000099_r0000.mcap.tmp-dead" not in names and "README.txt" in names
    assert not (d / ".index.json.tmp").exists()
    back = ReplayStore.load(d, None)  # None: the saved settings
    assert back.dv_ids() == st.dv_ids() and np.array_equal(back.dv_priorities(), st.dv_priorities())


def test_a_save_that_died_before_its_index_leaves_no_wrong_bag_behind(tmp_path, monkeypatch):
    """A save killed after its bags but before its index leaves bags the index does not know. The
    restarted store hands out those ids again; its next save must write its own episodes under those
    names, not take the dead save's bags for them."""
    import ppod_ros.algo.replay.persistence as replay

    d = tmp_path / "r"
    filled_store().save(d)
    dying = ReplayStore.load(d)
    dying.add_episode(ep(value=0.95, tag="lost"))  # a new D_V entry, and a refresh: a new revision
    dying.refresh_values(dying.dv_ids()[0], np.full(5, 0.97))

    def killed(*_a, **_k):
        raise KeyboardInterrupt("killed before the index")

    with monkeypatch.context() as m:
        m.setattr(replay, "atomic_write", killed)
        with pytest.raises(KeyboardInterrupt):
            dying.save(d)
    restarted = ReplayStore.load(d)  # the index before the dead save: its ids and revisions
    restarted.add_episode(ep(value=0.96, tag="kept"))
    restarted.refresh_values(restarted.dv_ids()[0], np.full(5, 0.98))
    assert set(restarted.dv_ids()) == set(dying.dv_ids())  # the same ids, other episodes and values
    restarted.save(d)
    back = ReplayStore.load(d)
    same_episodes(back.dv_episodes(), restarted.dv_episodes())
    assert np.array_equal(back.dv_priorities(), restarted.dv_priorities())


def test_a_snapshots_save_counts_for_the_store_it_was_taken_from(tmp_path, monkeypatch):
    """The replay node saves a snapshot from a thread: the store then knows those bags are written,
    and its next save writes only what is new."""
    import ppod_ros.algo.replay.persistence as replay

    st = filled_store()
    calls = []
    real = replay.write_episode
    monkeypatch.setattr(replay, "write_episode", lambda *a, **k: (calls.append(a[0].name), real(*a, **k))[1])
    st.snapshot().save(tmp_path / "r")
    assert len(calls) == len(st)
    st.add_episode(ep(value=0.95, tag="new"))
    st.save(tmp_path / "r")
    assert len(calls) == len(st) + 1


def test_a_failed_save_is_reported_and_the_owner_goes_on_unless_strict(tmp_path):
    """The replay node saves each success in its action callback: a full disk or a bad folder is
    logged through ``on_error``, not raised into the executor; its last save at shutdown raises."""
    from ppod_ros.algo.replay import BackgroundSaver

    blocked = tmp_path / "a_file"
    blocked.write_text("not a folder")
    errors = []
    saver = BackgroundSaver(filled_store(), blocked / "replay", on_error=errors.append)
    saver.save()
    assert len(errors) == 1 and "failed" in errors[0]
    with pytest.raises(OSError):
        saver.save(strict=True)
    with pytest.raises(OSError):
        BackgroundSaver(filled_store(), blocked / "replay").save()  # nobody to tell: it raises
    good = BackgroundSaver(filled_store(), tmp_path / "ok", on_error=errors.append)
    good.save()
    assert len(errors) == 1 and (tmp_path / "ok" / "index.json").is_file()


def test_save_to_a_new_directory_writes_everything(tmp_path):
    st = filled_store()
    st.save(tmp_path / "a")
    st.save(tmp_path / "b")
    assert len(list((tmp_path / "b" / "episodes").iterdir())) == len(st)
    assert ReplayStore.load(tmp_path / "b").stats() == st.stats()


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        ReplayStore.load(tmp_path / "none")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "index.json").write_text("{not json")
    with pytest.raises(ReplayStoreError, match="index.json"):
        ReplayStore.load(tmp_path / "bad")
    st = filled_store()
    d = tmp_path / "r"
    st.save(d)
    victim = d / "episodes" / sorted(p.name for p in (d / "episodes").iterdir())[-1]
    victim.write_bytes(victim.read_bytes()[:100])  # truncated bag
    with pytest.raises(EpisodeFileError, match=victim.name):
        ReplayStore.load(d, strict=True)
    back = ReplayStore.load(d)
    assert len(back) == len(st) - 1 and len(back.load_problems) == 1 and victim.name in back.load_problems[0]


def test_scheduler_choose_and_shared_rng_persistence(tmp_path):
    st = filled_store()
    sch = EpisodeScheduler(st, 3)  # shares the store's RNG
    assert sch.rng is st.rng
    for slot in (0, 1, 2, 0):
        kind, idx, e = sch.choose(slot)
        assert kind in ("live", "dr", "dv")
        assert (idx is None and e is None) if kind == "live" else st.get(idx) is e
    with pytest.raises(IndexError):
        sch.choose(3)
    st.save(tmp_path / "r", extra={"scheduler": sch.state_dict()})
    back = ReplayStore.load(tmp_path / "r")
    sch2 = EpisodeScheduler(back, 3)
    sch2.load_state_dict(back.extra["scheduler"])
    assert sch2.counts == sch.counts
    a = [sch.choose(i % 3)[:2] for i in range(30)]
    b = [sch2.choose(i % 3)[:2] for i in range(30)]
    assert a == b
    # an own-seeded scheduler restores its RNG from its state dict
    s1 = EpisodeScheduler(st, 2, seed=5)
    [s1.choose(0) for _ in range(7)]
    s2 = EpisodeScheduler(st, 2, seed=99)
    s2.load_state_dict(s1.state_dict())
    assert s1.rng.random() == s2.rng.random()
