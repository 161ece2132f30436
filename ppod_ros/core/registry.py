"""The algorithms, in one table: what each one replays, loads, optimises and rewards.

Every caller reads :data:`ALGORITHMS`; no caller compares algorithm names. Adding a baseline is
one entry here (plus its loss or reward transform in ``ppod_ros/algo``) and its test.

| name     | replays (rho, phi)   | demos into D_R | policy loss on replayed steps | reward            | trains      |
|----------|----------------------|----------------|-------------------------------|-------------------|-------------|
| ppod     | as configured        | yes (required) | PPO (importance-sampled)      | env               | online      |
| ppo      | never (rho = phi = 0)| no             | PPO                           | env               | online      |
| ppo_bc   | as configured        | yes (required) | behaviour cloning             | env               | online      |
| bc       | never                | yes (required) | behaviour cloning only        | none              | offline     |
| gail     | never                | yes (required) | PPO                           | discriminator     | online      |
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Algorithm:
    """What one algorithm needs from the shared machinery."""

    name: str
    replays: bool
    """episodes may be replayed from D_R / D_V (False: rho and phi are forced to 0)"""
    loads_demos: bool
    """the demonstrations in demo_dir are loaded into D_R"""
    bc_on_replays: bool
    """replayed steps (behaviour log-prob 0) update with a behaviour-cloning loss instead of PPO's"""
    reward: str
    """'env' (the task's reward) or 'gail' (the discriminator's reward replaces it)"""
    online: bool
    """trains from a live rollout (False: offline on the demonstrations, in process only)"""
    needs_demos: bool = False
    """refuses to start without demonstrations"""
    summary: str = ""


ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in (
        Algorithm(
            "ppod",
            replays=True,
            loads_demos=True,
            bc_on_replays=False,
            reward="env",
            online=True,
            needs_demos=True,
            summary="PPO+D: PPO on live and replayed episodes (D_R with rho, D_V with phi)",
        ),
        Algorithm(
            "ppo",
            replays=False,
            loads_demos=False,
            bc_on_replays=False,
            reward="env",
            online=True,
            summary="vanilla PPO (rho = phi = 0)",
        ),
        Algorithm(
            "ppo_bc",
            replays=True,
            loads_demos=True,
            bc_on_replays=True,
            reward="env",
            online=True,
            needs_demos=True,
            summary="PPO+BC: replayed episodes update with a behaviour-cloning loss",
        ),
        Algorithm(
            "bc",
            replays=False,
            loads_demos=True,
            bc_on_replays=False,
            reward="env",
            online=False,
            needs_demos=True,
            summary="behaviour cloning on the demonstrations only",
        ),
        Algorithm(
            "gail",
            replays=False,
            loads_demos=True,
            bc_on_replays=False,
            reward="gail",
            online=True,
            needs_demos=True,
            summary="GAIL: a discriminator's reward drives PPO",
        ),
    )
}


def algorithm(name: str) -> Algorithm:
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ValueError(f"unknown algo '{name}' (one of {', '.join(ALGORITHMS)})") from None
