"""The PPO update of a camera task alone, lever by lever: each variant in a fresh process, one run.

    .venv/bin/python bench/update_speed.py                        # one_box_easy (84x84, 14 x 1000), ~10 min
    .venv/bin/python bench/update_speed.py --config config/one_box_easy_mini.yaml --reps 3

The rollout storage is filled with random frames, actions and returns (the update's cost does not
depend on the values), then ``PPO.update`` runs ``--reps`` times; the first pass also pays for the
memory the process touches for the first time, the later ones are the steady state. For each
update: wall-clock seconds, user and system CPU seconds and minor page faults of the process
(``getrusage``), and the mean loss (the same in every variant to float round-off, but for
``+bf16``: the variants change speed only). ``act`` is the median of 100 ``model.act`` calls on
one batch of ``num_envs`` frames; the ``+spin`` variant also times it under
``torch.inference_mode`` and with the CNN's weights in ``channels_last`` (two acting levers that
were tried and not kept).

Variants, cumulative, each the one above plus one lever:

* ``before``: the model as before the speed work: ``nn.GRU`` over the runs between episode starts,
  the CNN over the whole minibatch at once, glibc's default allocator settings, libgomp's default
  spinning (``GOMP_SPINCOUNT`` unset);
* ``+allocator``: ``tune_allocator()`` and the CNN in chunks of 16 MB of frames;
* ``+gru``: ``masked_gru``, the GRU with its own backward pass;
* ``+spin``: ``GOMP_SPINCOUNT=1000`` (what ``ppod`` sets when it is unset);
* ``+bf16``: ``model.cnn_precision: bfloat16``, the CNN under bfloat16 autocast (opt-in: it
  changes the numbers, so its loss differs from the others by bfloat16's round-off).

Results are printed and saved to ``bench/results/update_speed.json`` with the load average.
Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {
    "before": {"tune": False, "chunk": 0, "fast_gru": False, "spin": None},
    "+allocator": {"tune": True, "chunk": 16 << 20, "fast_gru": False, "spin": None},
    "+gru": {"tune": True, "chunk": 16 << 20, "fast_gru": True, "spin": None},
    "+spin": {"tune": True, "chunk": 16 << 20, "fast_gru": True, "spin": "1000"},
    "+bf16": {"tune": True, "chunk": 16 << 20, "fast_gru": True, "spin": "1000", "cnn_precision": "bfloat16"},
}


def load() -> list[float]:
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


def worker(config: str, variant: dict, reps: int, args_acting: bool = False) -> dict:
    """One variant, in this (fresh) process."""
    sys.path.insert(0, str(ROOT))
    import numpy as np
    import torch

    from ppod_ros import experiment
    from ppod_ros.algo.models import CnnGruActorCritic
    from ppod_ros.core.config import load_config

    if not variant["tune"]:
        experiment.tune_allocator = lambda: False  # the factory calls it for camera tasks
    CnnGruActorCritic.encode_chunk_bytes = variant["chunk"] or (1 << 62)
    CnnGruActorCritic.fast_gru = variant["fast_gru"]
    precision = variant.get("cnn_precision", "float32")
    cfg = load_config(
        ROOT / config, ["log.tensorboard=false", "run_dir=/tmp/update_speed", f"model.cnn_precision={precision}"]
    )
    exp = experiment.build(cfg, log=lambda s: None)
    learner = exp.learner(cfg.num_envs)
    st, model = learner.storage, learner.model
    rng = np.random.default_rng(0)
    T, N = st.num_steps, st.num_envs
    for t in range(T):
        st.obs[t] = rng.integers(0, 256, size=st.obs.shape[1:], dtype=np.uint8)
    st.actions[:] = rng.integers(0, int(getattr(exp.action_space, "n", 2)), size=st.actions.shape)
    st.logps[:] = -2.0 * rng.random((T, N))
    st.logps[rng.random((T, N)) < 0.1] = 0.0  # some replayed steps
    st.values[:] = rng.random((T, N))
    st.rewards[:] = rng.random((T, N)) < 0.001
    st.starts[:] = rng.random((T, N)) < 0.003
    st.starts[0] = 1.0
    st.terminated[:] = rng.random((T, N)) < 0.003
    st.ptr[:] = T
    st.compute_returns(np.zeros(N), cfg.ppo.gamma, cfg.ppo.gae_lambda)

    def usage():
        r = resource.getrusage(resource.RUSAGE_SELF)
        return time.perf_counter(), r.ru_utime, r.ru_stime, r.ru_minflt

    obs = torch.from_numpy(st.obs[0].copy())
    h, s0 = model.initial_state(N), torch.ones(N)

    def act_ms(ctx) -> float:
        """Median of 100 ``model.act`` calls on one batch, in milliseconds."""
        ts = []
        for i in range(110):
            with ctx():
                t0 = time.perf_counter()
                model.act(obs, h, s0)
                if i >= 10:
                    ts.append(time.perf_counter() - t0)
        return 1000.0 * sorted(ts)[len(ts) // 2]

    out = {"threads": torch.get_num_threads(), "act_ms": act_ms(torch.no_grad), "updates": []}
    if args_acting:  # the acting levers that were tried and not kept (see docs/arenas.md)
        out["act_ms_inference_mode"] = act_ms(torch.inference_mode)
        model.cnn.to(memory_format=torch.channels_last)
        out["act_ms_channels_last"] = act_ms(torch.no_grad)
        model.cnn.to(memory_format=torch.contiguous_format)
    for _ in range(reps):
        torch.manual_seed(0)
        u0 = usage()
        stats = learner.ppo.update(st)
        u1 = usage()
        out["updates"].append(
            {
                "wall_s": u1[0] - u0[0],
                "user_s": u1[1] - u0[1],
                "sys_s": u1[2] - u0[2],
                "page_faults": u1[3] - u0[3],
                "loss": stats["loss"],
            }
        )
    out["frames_per_update"] = T * N
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="config/one_box_easy.yaml")
    ap.add_argument("--reps", type=int, default=2, help="updates per variant (the first warms the process)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "update_speed.json")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.config, VARIANTS[args.worker], args.reps, args.worker == "+spin")))
        return 0
    result = {
        "config": args.config,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "load_avg_start": load(),
        "variants": {},
    }
    for name in args.variants:
        env = dict(os.environ)
        env.pop("GOMP_SPINCOUNT", None)
        if VARIANTS[name]["spin"] is not None:
            env["GOMP_SPINCOUNT"] = VARIANTS[name]["spin"]
        la = load()
        cmd = [sys.executable, __file__, "--config", args.config, "--reps", str(args.reps), "--worker", name]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
        if proc.returncode != 0:
            raise SystemExit(f"variant {name} failed:\n{proc.stderr[-3000:]}")
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        r["load_avg"] = la
        result["variants"][name] = r
        ups = r["updates"]
        if "act_ms_inference_mode" in r:
            print(
                f"{name:11s} act under torch.inference_mode {r['act_ms_inference_mode']:.2f} ms, "
                f"with a channels_last CNN {r['act_ms_channels_last']:.2f} ms (no_grad: {r['act_ms']:.2f} ms)"
            )
        print(
            f"{name:11s} act {r['act_ms']:.2f} ms/batch | "
            + " | ".join(
                f"update {u['wall_s']:.1f} s (user {u['user_s']:.0f}, sys {u['sys_s']:.1f}, "
                f"{u['page_faults'] / 1e6:.2f} M faults, loss {u['loss']:.6f})"
                for u in ups
            ),
            flush=True,
        )
    result["load_avg_end"] = load()
    print(f"load average {result['load_avg_start']} at the start, {result['load_avg_end']} at the end")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
