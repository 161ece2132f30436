r"""The replay buffers of PPO+D (Libardi et al. 2021, Sec. 3.1; DESIGN.md §4) and the episode schedule.

Sources. Whenever an env slot's episode ends, its next episode is drawn from

* D_R (demonstrations and the agent's own successes) with probability rho,
* D_V (unsuccessful episodes with a high value estimate) with probability phi,
* the live environment with probability 1 - rho - phi            (rho + phi <= 1).

If a buffer is empty its probability goes to the live env. One uniform draw ``u`` per decision:
``dr`` if ``u < rho'``, ``dv`` if ``u < rho' + phi'``, else ``live`` (``rho'``, ``phi'`` zeroed for
empty buffers).

D_R. Starts with the demonstration(s) (:meth:`ReplayStore.add_demo`); every successful live episode
(return > ``success_threshold``) is appended; FIFO once it holds ``dr_capacity`` = |D_R|_0 entries;
the original demonstrations are never evicted while ``protect_demos`` (then the oldest agent
success goes first). Sampled uniformly.

D_V. Unsuccessful live episodes, prioritised by

    p_i = max_t V(s_t)                                  (NaN values ignored; no values: p_i = -inf)
    (t over the episode's states s_0..s_T, less s_T when it is terminal: the critic is never trained on a
    terminal state (GAE bootstraps 0 there), so its V(s_T) must not rank a failure that crashed)
    q_i = p_i - m + eps                                 (shift so that q_i > 0; eps = PRIORITY_EPS)
    P(i) = q_i^alpha / sum_k q_k^alpha                  (alpha = 10: an EXPONENT, not a factor)

with the shift ``m`` set by ``priority_shift``: ``'nonneg'`` (default) m = min(0, min_k p_k), i.e.
shift only as far as needed to make every p_i >= 0, so P(i) is the paper's p_i^alpha / sum p_k^alpha
whenever the priorities are already non-negative; ``'min'`` m = min_k p_k, always move the lowest
entry to eps (shift-invariant, but with alpha = 10 it concentrates nearly all the mass on the top
entries: q = (0, 0.05, 0.1) + eps gives P = (~0, 0.001, 0.999)). Computed in log space
(``exp(alpha log q_i - logsumexp)``) so alpha = 10 cannot overflow. eps (``PRIORITY_EPS = 1e-6``,
value units) only makes the shift well defined: one entry, or entries of equal priority, get equal
probability; entries with no values count as q = eps, the lowest possible. A new
unsuccessful episode enters while D_V has room; when D_V is full it replaces the lowest-priority
entry only if its own priority is strictly higher (ties: the oldest lowest entry goes). When a
D_V episode has been replayed its stored values are replaced by the current critic's
(:meth:`ReplayStore.refresh_values`) and its priority recomputed (paper: "values are only updated
for the replayed transitions"). While phi = 0 no episode enters D_V (it could never be replayed).

Schedule (Eq. 5), on every success added to D_R, with phi0 = phi at the start and |D_V|_0 the
initial D_V capacity:

    rho   <- rho + phi0 / |D_V|_0        phi   <- phi - phi0 / |D_V|_0
    |D_V| <- |D_V| - 1                   |D_R| <- |D_R| + 1        (|D| = |D_R| + |D_V| constant)

clipped so that phi >= 0, rho <= rho0 + phi0 and no capacity is negative: after |D_V|_0 successes
phi = 0, rho = rho0 + phi0, |D_V| = 0 and nothing changes any more. Closed form after n successes,
k = min(n, |D_V|_0): rho = rho0 + k phi0/|D_V|_0, phi = phi0 - k phi0/|D_V|_0, |D_V| = |D_V|_0 - k,
|D_R| = |D_R|(0) + k (:meth:`Schedule.after`). The increment is divided by |D_V|_0, not by the D_R
capacity (the authors' code did the latter). When the D_V capacity shrinks, D_V drops its
lowest-priority entries.

Capacities (paper, Appendix A: |D| = 51, |D_V|_0 = 50, |D_R|_0 = 51). The config gives
``dv_capacity`` = |D_V|_0 and ``dr_capacity`` = |D_R|_0, D_R's *maximum* size (= |D|). The Eq. 5
D_R capacity therefore starts at |D| - |D_V|_0 (= 1, the single demonstration) and reaches |D_R|_0
exactly when D_V's capacity is exhausted; D_R's FIFO bound is |D_R|_0 throughout. With one
demonstration the two coincide at every step (D_R gains one entry per success); with more
demonstrations than |D| - |D_V|_0 the fixed bound keeps the agent's first successes instead of
evicting them at once. A success always finds room (if protected demonstrations alone fill D_R,
the newest success is kept beyond the bound).

Persistence (:mod:`~ppod_ros.algo.replay.persistence`). :meth:`ReplayStore.save` writes every episode as one MCAP bag
(:func:`ppod_ros.io.bags.write_episode`) under ``episodes/`` and an ``index.json`` with the schedule,
the RNG state, the order of both buffers and which entries are demonstrations. Incremental: a bag is
written once per (entry, value revision); atomic: bags are written to temporary names and renamed,
the index is replaced atomically, and only then are bags no longer referenced deleted, so a crash at
any point leaves the previous or the new state. :meth:`ReplayStore.load` restores everything, so
the next samples after a restart are those the saved store would have drawn.

Modules: :mod:`~ppod_ros.algo.replay.schedule` (priorities, Eq. 5, the per-slot source choice),
:mod:`~ppod_ros.algo.replay.buffers` (:class:`ReplayStore`: D_R and D_V),
:mod:`~ppod_ros.algo.replay.persistence` (bags and index on disk, background saves).
"""

from ppod_ros.algo.replay.buffers import ReplayStore, ReplayStoreError
from ppod_ros.algo.replay.persistence import INDEX_NAME, BackgroundSaver, load_store, save_store
from ppod_ros.algo.replay.schedule import (
    PRIORITY_EPS,
    PRIORITY_SHIFTS,
    SOURCES,
    EpisodeScheduler,
    Schedule,
    episode_priority,
    sampling_probabilities,
)

__all__ = [
    "INDEX_NAME",
    "PRIORITY_EPS",
    "PRIORITY_SHIFTS",
    "SOURCES",
    "BackgroundSaver",
    "EpisodeScheduler",
    "ReplayStore",
    "ReplayStoreError",
    "Schedule",
    "episode_priority",
    "load_store",
    "sampling_probabilities",
    "save_store",
]
