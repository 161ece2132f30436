"""The cost of watching: training frames/s of one ROS stack with no view, and with ``ppod view`` and
1 or 3 pages open in headless Chromium.

    .venv/bin/python bench/view_overhead.py                                   # one_box_easy_mini, 8 slots
    .venv/bin/python bench/view_overhead.py --window 60 --repeats 2 --pages 0 1 3
    .venv/bin/python bench/view_overhead.py --client remote --pages 0 1 --executors rclpy events

One ``ppod launch`` runs the whole time (``ros.preview_hz`` 10 in every phase, so that the only
difference is the view); the phases take turns on it, ``repeats`` rounds of ``--pages`` in order:

* ``0``: nothing watches (no view process);
* ``N``: ``ppod view --config CONFIG`` (default ``--camera auto``) and N pages on it: headless
  Chromium on this machine (``--client chromium``, the default), or (``--client remote``) N
  WebSocket readers that take every message the page would get but decode and paint nothing,
  which is what the training machine pays when the browsers run on other machines (the view
  process and the sending).

Each phase waits ``--settle`` s after its pages are connected and showing frames, then measures for
``--window`` s: training throughput is the learner's ``frames`` from ``/diagnostics`` (the
transitions it trained on) over wall-clock time; with pages open, each tile's frame rate in the
first page (its ``data-frames`` over the window), the CPU use of the view process and of the pages
(each browser with its renderer processes, or each reader). Results are printed and saved to
``bench/results/view_overhead.json`` with the load average before and after. A phase's frames/s is
compared with the mean of the no-view phases; the rounds interleave so that a drift of the run
(longer episodes, a growing D_V) is shared by all conditions.

The stack runs on ``--domain-id`` (default 143) with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
unless set.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ppod_ros.ros.environment import apply_ros_defaults, ros_environment  # noqa: E402


class Proc:
    def __init__(self, cmd: list[str], env: dict, log: Path):
        self.log = log
        self._fh = open(log, "wb")
        self.p = subprocess.Popen(
            cmd, env=env, stdout=self._fh, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True
        )

    def text(self) -> str:
        self._fh.flush()
        return self.log.read_text(errors="replace")

    def wait_for(self, pattern: str, timeout: float) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = re.search(pattern, self.text())
            if m:
                return m
            if self.p.poll() is not None:
                break
            time.sleep(0.2)
        raise RuntimeError(f"'{pattern}' not in {self.log} within {timeout} s:\n{self.text()[-3000:]}")

    def stop(self, grace: float = 20.0) -> None:
        for sig, wait in ((signal.SIGINT, grace), (signal.SIGKILL, 5.0)):
            if self.p.poll() is not None:
                break
            try:
                os.killpg(self.p.pid, sig)
                self.p.wait(wait)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                continue
        self._fh.close()


class Frames:
    """The learner's ``frames`` and the replay node's badges from /diagnostics, on a private node."""

    def __init__(self, domain_id: int):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        from ppod_ros.ros.topics import qos

        apply_ros_defaults(domain_id)  # this process joins DDS too: LOCALHOST unless the user set otherwise
        self.rclpy, self.context = rclpy, Context()
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("_view_overhead", context=self.context)
        self.samples: list[tuple[float, float]] = []  # (monotonic, frames)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on, qos("diagnostics"))
        self.ex = SingleThreadedExecutor(context=self.context)
        self.ex.add_node(self.node)

    def _on(self, msg) -> None:
        for st in msg.status:
            v = {kv.key: kv.value for kv in st.values}
            if "fps" in v and "frames" in v:
                self.samples.append((time.monotonic(), float(v["frames"])))

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=min(0.1, max(0.0, end - time.monotonic())))

    def rate(self, t0: float, t1: float) -> float | None:
        pts = [(t, f) for t, f in self.samples if t0 <= t <= t1]
        if len(pts) < 2 or pts[-1][0] <= pts[0][0]:
            return None
        return (pts[-1][1] - pts[0][1]) / (pts[-1][0] - pts[0][0])

    def close(self) -> None:
        self.ex.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _tree_cpu_s(pid: int) -> float:
    """CPU seconds of a process and every live descendant (a browser's renderer and GPU processes)."""
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
    tree, todo = set(), [pid]
    while todo:
        p = todo.pop()
        tree.add(p)
        todo.extend(c for c, pp in parent.items() if pp == p and c not in tree)
    total = 0.0
    for p in tree:
        try:
            total += _cpu_s(p)
        except (OSError, ValueError, IndexError):
            continue  # it exited meanwhile
    return total


def _page_pid(page) -> int:
    return page.proc.p.pid if isinstance(page, RemotePage) else page.service.process.pid


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _browser(tmp: Path, i: int):
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    opts = Options()
    opts.binary_location = shutil.which("chromium")
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,1300"):
        opts.add_argument(a)
    service = Service(shutil.which("chromedriver"), log_output=str(tmp / f"chromedriver_{i}.log"))
    return webdriver.Chrome(service=service, options=opts)


def _counts(page) -> dict[int, int]:
    return page.tile_frames() if isinstance(page, RemotePage) else _tile_frames(page)


def _tile_frames(drv) -> dict[int, int]:
    return {
        int(k): int(v)
        for k, v in drv.execute_script(
            "return Object.fromEntries([...document.querySelectorAll('.tile')]"
            ".map(t => [t.dataset.slot, t.dataset.frames]))"
        ).items()
    }


class RemotePage:
    """A WebSocket reader in its own process (``--read-ws``): counts the frames of each tile."""

    def __init__(self, url: str, tmp: Path, i: int):
        self.counts = tmp / f"remote_{i}_{time.monotonic_ns()}.json"
        ws = url.replace("http://", "ws://").rstrip("/") + "/ws"
        cmd = [sys.executable, __file__, "--read-ws", ws, "--counts", str(self.counts)]
        self.proc = Proc(cmd, {**os.environ}, tmp / f"{self.counts.stem}.log")

    def tile_frames(self) -> dict[int, int]:
        try:
            return {int(k): v for k, v in json.loads(self.counts.read_text()).items()}
        except (OSError, ValueError):
            return {}

    def quit(self) -> None:
        self.proc.stop(grace=2.0)


def read_ws(url: str, counts: Path) -> None:
    """The remote page: read every message, count binary frames per slot, write the counts each second."""
    import asyncio
    import struct

    import aiohttp

    header = struct.Struct("<BHIiI")

    async def run() -> None:
        seen: dict[int, int] = {}
        next_write = 0.0
        async with aiohttp.ClientSession() as session, session.ws_connect(url, max_msg_size=0) as ws:
            async for m in ws:
                if m.type == aiohttp.WSMsgType.BINARY and len(m.data) >= header.size:
                    slot = header.unpack_from(m.data)[1]
                    seen[slot] = seen.get(slot, 0) + 1
                if time.monotonic() >= next_write:
                    next_write = time.monotonic() + 1.0
                    tmp = counts.with_suffix(".tmp")
                    tmp.write_text(json.dumps(seen))
                    tmp.replace(counts)

    asyncio.run(run())


def phase(args, frames: Frames, env: dict, tmp: Path, pages: int, tag: str, executor: str = "events") -> dict:
    view, drivers = None, []
    try:
        if pages:
            port = _free_port()
            prof = []
            if args.profile is not None:
                prof = ["-m", "cProfile", "-o", str(Path(args.profile) / f"view_{tag}.prof")]
            view = Proc(
                [sys.executable, *prof, "-m", "ppod_ros.tools.cli", "view", "--config", args.config]
                + ["--port", str(port), "--executor", executor]
                + [a for s in args.overrides for a in ("--set", s)],
                env,
                tmp / f"view_{tag}.log",
            )
            url = view.wait_for(r"serving (http://\S+/)", 120).group(1)
            for i in range(pages):
                if args.client == "remote":
                    drivers.append(RemotePage(url, tmp, i))
                    continue
                d = _browser(tmp, i)
                d.get(url)
                drivers.append(d)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:  # every page shows frames in every slot
                frames.spin(1.0)
                counts = [_counts(d) for d in drivers]
                if all(len(c) >= args.slots and min(c.values()) > 0 for c in counts):
                    break
            else:
                raise RuntimeError(f"the pages show no frames: {counts}")
        frames.spin(args.settle)
        before = _counts(drivers[0]) if drivers else {}
        cpu0 = _cpu_s(view.p.pid) if view is not None else 0.0
        page_cpu0 = sum(_tree_cpu_s(_page_pid(d)) for d in drivers)
        t0 = time.monotonic()
        frames.spin(args.window)
        t1 = time.monotonic()
        cpu1 = _cpu_s(view.p.pid) if view is not None else 0.0
        page_cpu1 = sum(_tree_cpu_s(_page_pid(d)) for d in drivers)
        after = _counts(drivers[0]) if drivers else {}
        tile_hz = {k: (after.get(k, 0) - before.get(k, 0)) / (t1 - t0) for k in after}
        fps = frames.rate(t0, t1)
        out = {"pages": pages, "client": args.client if pages else None, "fps": fps, "window_s": round(t1 - t0, 1)}
        if pages:
            out["executor"] = executor
        if view is not None:
            out["view_cpu_pct"] = round(100 * (cpu1 - cpu0) / (t1 - t0), 1)  # of one core
            out["pages_cpu_pct"] = round(100 * (page_cpu1 - page_cpu0) / (t1 - t0), 1)  # all pages, of one core
        if tile_hz:
            out["tile_hz_min"] = round(min(tile_hz.values()), 2)
            out["tile_hz_mean"] = round(sum(tile_hz.values()) / len(tile_hz), 2)
        rate = f"{fps:.1f} frames/s" if fps is not None else "no frames measured"
        what = f"{pages} page(s), {executor}" if pages else "no view"
        print(f"  {tag}: {what}: {rate}" + (f", tiles >= {out['tile_hz_min']} Hz" if tile_hz else ""))
        return out
    finally:
        for d in drivers:
            d.quit()
        if view is not None:
            view.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="config/one_box_easy_mini.yaml")
    ap.add_argument("--pages", type=int, nargs="+", default=[0, 1, 3], help="phases per round (0: no view)")
    ap.add_argument("--repeats", type=int, default=2, help="rounds")
    ap.add_argument("--window", type=float, default=45.0, help="seconds measured per phase")
    ap.add_argument("--settle", type=float, default=10.0, help="seconds before a phase's window")
    ap.add_argument("--warmup", type=float, default=30.0, help="seconds of training before the first phase")
    ap.add_argument("--domain-id", type=int, default=143)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="GROUP.KEY=VALUE")
    ap.add_argument(
        "--client",
        choices=("chromium", "remote"),
        default="chromium",
        help="pages: headless Chromium here, or readers standing in for browsers on other machines",
    )
    ap.add_argument(
        "--executors",
        nargs="+",
        choices=("rclpy", "events"),
        default=["events"],
        help="ppod view --executor: each phase with pages runs once per executor (summary keys N/EXECUTOR "
        "when more than one)",
    )
    ap.add_argument(
        "--profile",
        default=None,
        metavar="DIR",
        help="run each view under cProfile (its main thread: the ROS side, not the web thread), "
        "DIR/view_<tag>.prof; needs --out (profiled speeds are not the view's)",
    )
    ap.add_argument("--out", default=None, help="default: bench/results/view_overhead[_remote].json")
    ap.add_argument("--read-ws", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--counts", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.read_ws:
        read_ws(args.read_ws, Path(args.counts))
        return 0
    if len(set(args.executors)) != len(args.executors):
        ap.error("--executors: each executor once")
    if args.profile is not None:
        if args.out is None:
            ap.error("--profile needs --out: a profiled run must not replace the saved results")
        args.profile = str(Path(args.profile).resolve())
        Path(args.profile).mkdir(parents=True, exist_ok=True)
    suffix = "" if args.client == "chromium" else "_remote"
    args.out = args.out or str(REPO / "bench" / "results" / f"view_overhead{suffix}.json")
    from ppod_ros.core.config import load_config

    args.slots = load_config(args.config, args.overrides).num_envs
    env = ros_environment(domain_id=args.domain_id)
    env["PYTHONUNBUFFERED"] = "1"
    load_before = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="view_overhead_"))
    sets = ["ros.preview_hz=10", "log.tensorboard=false", *args.overrides]
    launch = Proc(
        [sys.executable, "-m", "ppod_ros.tools.cli", "launch", args.config, "--domain-id", str(args.domain_id)]
        + ["--run-dir", str(tmp / "run"), "--frames", "1000000000", "--no-color"]
        + [a for s in sets for a in ("--set", s)],
        env,
        tmp / "launch.log",
    )
    frames = Frames(args.domain_id)
    results = []
    try:
        launch.wait_for(r"update 1:", 600)
        frames.spin(args.warmup)
        for r in range(args.repeats):
            for pages in args.pages:
                for ex in args.executors if pages else ["events"]:
                    tag = f"r{r}p{pages}" + (f"_{ex}" if len(args.executors) > 1 and pages else "")
                    results.append({"round": r, **phase(args, frames, env, tmp, pages, tag, ex)})
    finally:
        frames.close()
        launch.stop()
    base = [x["fps"] for x in results if x["pages"] == 0 and x["fps"]]
    ref = sum(base) / len(base) if base else None
    summary = {}
    for pages in args.pages:
        for ex in args.executors if pages else [None]:
            rows = [x for x in results if x["pages"] == pages and x.get("executor") == ex]
            key = str(pages) if ex is None or len(args.executors) == 1 else f"{pages}/{ex}"
            vals = [x["fps"] for x in rows if x["fps"]]
            if not vals:
                continue
            mean = sum(vals) / len(vals)
            summary[key] = {
                "fps_mean": round(mean, 2),
                "relative": round(mean / ref, 4) if ref else None,
                "tile_hz_min": min((x.get("tile_hz_min", 0) for x in rows), default=None) if pages else None,
            }
            if ex is not None:
                summary[key]["executor"] = ex
            for name in ("view_cpu_pct", "pages_cpu_pct"):
                cpu = [x[name] for x in rows if name in x]
                if cpu:
                    summary[key][name] = round(sum(cpu) / len(cpu), 1)
    report = {
        "config": args.config,
        "client": args.client,
        "slots": args.slots,
        "overrides": sets,
        "executors": args.executors,
        "profile": args.profile,
        "window_s": args.window,
        "load_before": [round(x, 2) for x in load_before],
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "cores": os.cpu_count(),
        "phases": results,
        "summary": summary,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    print(f"load average before {report['load_before']}, after {report['load_after']}; saved {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
