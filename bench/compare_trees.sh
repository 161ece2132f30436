#!/usr/bin/env bash
# Speed check of a change: run bench/ppo_vs_sb3.py and bench/ros_overhead.py on two source trees
# (BEFORE and AFTER, e.g. a `git worktree` of the parent commit and this checkout) back to back, in
# one invocation on the same machine, with the same venv. Run it alone on the machine.
#
#   git worktree add /tmp/before <commit>
#   bash bench/compare_trees.sh /tmp/before . [ppo_steps]    # -> bench/results/compare_trees/
#
# Each tree's benchmark code runs against its own package (PYTHONPATH set to the tree, also for
# the node processes it starts). Results: one JSON per tree and benchmark, and summary.txt.
set -euo pipefail
before=$(cd "$1" && pwd); after=$(cd "$2" && pwd); steps=${3:-100000}
py=${PYTHON:-$after/.venv/bin/python}
out="$after/bench/results/compare_trees"; mkdir -p "$out"
export ROS_AUTOMATIC_DISCOVERY_RANGE=${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}
{
  echo "before: $before ($(git -C "$before" rev-parse --short HEAD))"
  echo "after:  $after ($(git -C "$after" rev-parse --short HEAD)$(git -C "$after" diff --quiet || echo ', with uncommitted changes'))"
  echo "machine: $(nproc) cores, $(uname -m), load at start: $(cut -d' ' -f1-3 /proc/loadavg)"
} | tee "$out/summary.txt"
for round in 1 2; do
  for tree in before after; do
    dir=${!tree}
    echo "== round $round, $tree: ppo_vs_sb3 ($steps steps), ros_overhead (test_corridor)" | tee -a "$out/summary.txt"
    (cd "$dir" && PYTHONPATH="$dir" "$py" bench/ppo_vs_sb3.py --steps "$steps" --seeds 0 \
        --out "$out/ppo_vs_sb3_${tree}_$round.json" > "$out/ppo_vs_sb3_${tree}_$round.log" 2>&1)
    (cd "$dir" && PYTHONPATH="$dir" "$py" bench/ros_overhead.py --domain-id 143 \
        --out "$out/ros_overhead_${tree}_$round.json" > "$out/ros_overhead_${tree}_$round.log" 2>&1)
    echo "   load after: $(cut -d' ' -f1-3 /proc/loadavg)" | tee -a "$out/summary.txt"
  done
done
"$py" - "$out" <<'EOF' | tee -a "$out/summary.txt"
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
def get(d, *path):
    for p in path:
        d = d[p] if isinstance(d, dict) and p in d else (d[0] if isinstance(d, list) and d else None)
        if d is None:
            return None
    return d
print(f"{'figure':46s} {'before r1':>10s} {'after r1':>10s} {'before r2':>10s} {'after r2':>10s}")
rows = {}
for f in sorted(out.glob("*.json")):
    name, tree, rnd = f.stem.rsplit("_", 2)
    data = json.loads(f.read_text())
    def walk(d, prefix=""):
        if isinstance(d, dict):
            for k, v in d.items():
                walk(v, f"{prefix}{k}.")
        elif isinstance(d, list) and d and isinstance(d[0], dict):
            walk(d[0], prefix)
        elif isinstance(d, (int, float)) and not isinstance(d, bool) and any(
                s in prefix for s in ("per_s", "fps", "steps_s", "ratio", "cpu")):
            rows.setdefault(f"{name}.{prefix[:-1]}", {})[(tree, rnd)] = d
    walk(data)
for k, v in sorted(rows.items()):
    cells = [v.get((t, r)) for r in ("1", "2") for t in ("before", "after")]
    print(f"{k[:46]:46s} " + " ".join(f"{c:10.1f}" if c is not None else f"{'-':>10s}" for c in cells))
EOF
