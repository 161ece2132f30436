"""``ppod buffers``: what a run's D_R and D_V hold, from its saved replay store.

    ppod buffers RUN_DIR                      # one line per stored episode
    ppod buffers RUN_DIR --out buffers.png    # and a picture: frames and V(s_t) of each episode
    ppod buffers RUN_DIR --json               # the same table as JSON

``RUN_DIR`` is a run folder of ``ppod train`` or ``ppod launch`` (its ``replay/`` subfolder), or a
replay folder itself. Nothing is written there: the store is read as a resume would read it.

Each line: the buffer, the entry's id, whether it is a demonstration, its length and return, the
highest value the learner gave its states (D_V's priority, Eq. 3 of the paper) and the step where
that maximum lies, the chance that a draw from its buffer picks it (P(i) of Eq. 2 in D_V, uniform
in D_R), and the chance that the next episode started is this one (that times rho or phi). D_V is
listed by priority, highest first; D_R in its FIFO order, oldest first. The picture has one row
per episode, the ``--episodes`` highest-priority D_V entries and then the ``--episodes`` newest of
D_R: ``--frames`` observations evenly spaced over the episode, the frame at the highest value
outlined in red (camera tasks), and V(s_t) over t.

Every stored episode is read whole, frames included: about 0.3 GB for a full store of the reduced
arenas (101 episodes of up to 250 frames at 64x64), about 2 GB for the full arenas. Reading a
store while its run saves can find a bag that the save has just replaced: the store is then read
again (three tries), and a table that still misses entries says so.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from ppod_ros.algo.replay.persistence import INDEX_NAME, load_store
from ppod_ros.core.episode import Episode

TRIES = 3


def replay_dir(path: Path) -> Path:
    """The replay folder of a run folder, or ``path`` itself when it holds an index."""
    path = Path(path)
    for d in (path / "replay", path):
        if (d / INDEX_NAME).is_file():
            return d
    raise FileNotFoundError(f"{path}: no saved replay store here (looked for {INDEX_NAME} in it and in its replay/)")


def read_store(directory: Path):
    """The saved store, read again (up to :data:`TRIES` times) while a concurrent save makes bags
    go missing; the last try's ``load_problems`` say what is still left out."""
    for _ in range(TRIES):
        store = load_store(directory)
        if not store.load_problems:
            break
    return store


def _row(buffer: str, id_: int, demo: bool, ep: Episode, p_in_buffer: float, p_buffer: float) -> dict:
    v = np.asarray(ep.values, dtype=np.float64)
    if ep.ends_terminal:  # as the priority: V(s_T) of a terminal state is no estimate (episode_priority)
        v = v[:-1]
    finite = np.isfinite(v)
    t_max = int(np.argmax(np.where(finite, v, -np.inf))) if finite.any() else None
    return {
        "buffer": buffer,
        "id": int(id_),
        "demo": bool(demo),
        "length": len(ep),
        "return": ep.ret,
        "success": ep.success,
        "max_value": float(v[t_max]) if t_max is not None else None,
        "t_max_value": t_max,
        "p_in_buffer": p_in_buffer,
        "p_next": p_buffer * p_in_buffer,
    }


def buffer_table(store) -> list[dict]:
    """One row per stored episode: D_V by priority (highest first), then D_R in FIFO order."""
    src = store.source_probabilities()
    dv = zip(store.dv_ids(), store.dv_episodes(), store.dv_probabilities())
    rows = [_row("D_V", i, False, ep, float(p), src["dv"]) for i, ep, p in dv]
    rows.sort(key=lambda r: -math.inf if r["max_value"] is None else r["max_value"], reverse=True)
    n = len(store.dr_ids())
    dr = zip(store.dr_ids(), store.dr_episodes())
    rows += [_row("D_R", i, store.is_demo(i), ep, 1.0 / n, src["dr"]) for i, ep in dr]
    return rows


def _finite(x):
    """JSON has no NaN: non-finite floats become null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return x


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def format_table(rows: list[dict], stats: dict) -> str:
    head = (
        f"rho {stats['rho']:.3f}  phi {stats['phi']:.3f}  |D_R| {stats['dr_size']}  |D_V| {stats['dv_size']} "
        f"(capacity {stats['dv_capacity']})  successes {stats['n_successes']}  demos {stats['n_demos']}"
    )
    cols = f"{'buffer':6} {'id':>7} {'source':6} {'length':>6} {'return':>8} {'max V':>7} {'at t':>5}"
    lines = [head, f"{cols} {'P(buf)':>7} {'P(next)':>8}"]
    for r in rows:
        lines.append(
            f"{r['buffer']:6} {r['id']:>7} {'demo' if r['demo'] else 'live':6} {r['length']:>6} "
            f"{r['return']:>8.3f} {_fmt(r['max_value'], '7.3f'):>7} {_fmt(r['t_max_value'], 'd'):>5} "
            f"{r['p_in_buffer']:>7.3f} {r['p_next']:>8.4f}"
        )
    return "\n".join(lines)


def draw(store, rows: list[dict], out: Path, frames: int = 8, episodes: int = 10) -> Path:
    """One row per episode, the ``episodes`` first D_V rows (the highest priorities) and the
    ``episodes`` last D_R rows (the newest): frames and V(s_t)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [r for r in rows if r["buffer"] == "D_V"][:episodes] + [r for r in rows if r["buffer"] == "D_R"][-episodes:]
    if not shown:
        raise ValueError("both buffers are empty: nothing to draw")
    eps = {r["id"]: store.get(r["id"]) for r in shown}
    image = all(e is not None and e.obs.ndim == 4 for e in eps.values())
    cols = frames + 3 if image else 1
    fig = plt.figure(figsize=(1.3 * cols if image else 8, 1.4 * len(shown)), layout="constrained")
    grid = fig.add_gridspec(len(shown), cols)
    for k, r in enumerate(shown):
        ep = eps[r["id"]]
        label = f"{r['buffer']} {r['id']}{' demo' if r['demo'] else ''}\nT={r['length']} R={r['return']:.2f}"
        if image:
            idx = np.unique(np.linspace(0, len(ep.obs) - 1, frames).round().astype(int))
            for j, t in enumerate(idx):
                ax = fig.add_subplot(grid[k, j])
                ax.imshow(ep.obs[t])
                ax.set_xticks([]), ax.set_yticks([])
                ax.set_xlabel(f"t={t}", fontsize=6, labelpad=1)
                if j == 0:
                    ax.set_ylabel(label, fontsize=6)
            if r["t_max_value"] is not None:
                ax = fig.add_subplot(grid[k, frames])
                ax.imshow(ep.obs[r["t_max_value"]])
                ax.set_xticks([]), ax.set_yticks([])
                for s in ax.spines.values():
                    s.set_color("red")
                    s.set_linewidth(2)
                ax.set_xlabel(f"max V at t={r['t_max_value']}", fontsize=6, labelpad=1)
            ax = fig.add_subplot(grid[k, frames + 1 :])
        else:
            ax = fig.add_subplot(grid[k, 0])
            ax.set_ylabel(label, fontsize=6)
        ax.plot(np.arange(len(ep.values)), ep.values, lw=0.8)
        if r["t_max_value"] is not None:
            ax.axvline(r["t_max_value"], color="red", lw=0.6)
        ax.tick_params(labelsize=5)
        ax.set_title("V(s_t)", fontsize=6, pad=1)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ppod buffers", description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", type=Path, help="a run folder (its replay/) or a replay folder")
    ap.add_argument("--out", type=Path, help="also draw the episodes to this PNG")
    ap.add_argument("--frames", type=int, default=8, help="frames per episode in the picture (8)")
    ap.add_argument("--episodes", type=int, default=10, help="episodes of each buffer in the picture (10)")
    ap.add_argument("--json", action="store_true", help="print the table as JSON")
    args = ap.parse_args(argv)
    if args.frames < 1 or args.episodes < 1:
        print("ppod buffers: --frames and --episodes must be at least 1", file=sys.stderr)
        return 2
    try:
        store = read_store(replay_dir(args.run_dir))
    except (FileNotFoundError, ValueError) as exc:
        print(f"ppod buffers: {exc}", file=sys.stderr)
        return 2
    for problem in store.load_problems:
        print(f"ppod buffers: skipped {problem}", file=sys.stderr)
    if store.load_problems:
        print(f"ppod buffers: {len(store.load_problems)} entries are missing from the table", file=sys.stderr)
    rows = buffer_table(store)
    stats = store.stats()
    if args.json:
        print(json.dumps(_finite({"stats": stats, "episodes": rows, "partial": bool(store.load_problems)}), indent=1))
    else:
        print(format_table(rows, stats))
    if args.out is not None:
        try:
            print(f"drawn: {draw(store, rows, args.out, args.frames, args.episodes)}", file=sys.stderr)
        except ValueError as exc:
            print(f"ppod buffers: {exc}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
