"""What a browser pays to show camera tiles: headless Chromium's CPU for a bare page of 8 tiles, each
updated 10 (or 5) times a second with 64x64 JPEG frames of one_box_easy_mini, painted two ways:

* ``img``: a new blob URL on an ``<img>`` per frame (the first ``ppod view`` page);
* ``canvas``: ``createImageBitmap`` off the main thread, drawn on a canvas once per animation
  frame (the page ``ppod view`` serves now).

    .venv/bin/python bench/view_tiles.py            # -> bench/results/view_tiles.json

No ROS and no training: only the browser, so the figure is the page's own cost. Each variant runs
in a fresh browser for ``--seconds`` after a 5 s warm-up, in the order given twice over (img,
canvas, img, canvas: a drift of the machine is shared); the CPU is the browser's whole process tree
(user + system) over the window, in % of one core. Run it alone on the machine. Needs Chromium,
chromedriver and selenium (``make install`` + Debian's ``chromium chromium-driver``).
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))

from view_overhead import _tree_cpu_s  # noqa: E402

PAGE = """<!doctype html><html><body><div id=t style="display:grid;grid-template-columns:repeat(4,150px);gap:8px"></div>
<script>
const J = %(frames)s.map(b => Uint8Array.from(atob(b), c => c.charCodeAt(0)));
const MODE = "%(mode)s", HZ = %(hz)d, tiles = [];
for (let i = 0; i < 8; i++) {
  const el = document.createElement(MODE === "img" ? "img" : "canvas");
  el.style.width = "150px"; el.style.height = "150px"; el.style.imageRendering = "pixelated";
  if (MODE !== "img") { el.width = 64; el.height = 64; }
  document.getElementById("t").appendChild(el);
  tiles.push({ el, url: null, pending: null });
}
let k = 0, raf = 0;
window.shown = 0;
function paint() {
  raf = 0;
  for (const t of tiles) if (t.pending) {
    t.el.getContext("2d").drawImage(t.pending, 0, 0); t.pending.close(); t.pending = null; window.shown++;
  }
}
setInterval(() => {
  for (const t of tiles) {
    const blob = new Blob([J[(k++) %% J.length]], { type: "image/jpeg" });
    if (MODE === "img") {
      const u = URL.createObjectURL(blob), old = t.url;
      t.url = u; t.el.onload = () => old && URL.revokeObjectURL(old); t.el.src = u; window.shown++;
    } else {
      createImageBitmap(blob).then((bm) => {
        if (t.pending) t.pending.close();
        t.pending = bm;
        if (!raf) raf = requestAnimationFrame(paint);
      });
    }
  }
}, 1000 / HZ);
</script></body></html>"""


def frames(n: int = 30) -> list[str]:
    """``n`` JPEG frames (base64) of one_box_easy_mini under random actions, as ``ppod view`` sends them."""
    import gymnasium as gym
    import numpy as np

    import ppod_ros.envs  # noqa: F401 - registers the arenas
    from ppod_ros.tools.view.model import encode_jpeg

    env = gym.make("ppod_ros/OneBoxEasyMini-v0")
    env.reset(seed=0)
    env.action_space.seed(0)
    out = []
    for _ in range(n):
        obs, *_ = env.step(env.action_space.sample())
        rgb = obs if obs.shape[-1] == 3 else np.moveaxis(obs, 0, -1)
        out.append(base64.b64encode(encode_jpeg(np.ascontiguousarray(rgb[..., :3]))).decode())
    env.close()
    return out


def measure(page: Path, seconds: float) -> dict:
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    opts = Options()
    opts.binary_location = shutil.which("chromium")
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,1300"):
        opts.add_argument(a)
    drv = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=opts)
    try:
        drv.get(page.as_uri())
        time.sleep(5.0)
        pid = drv.service.process.pid
        c0, s0, t0 = _tree_cpu_s(pid), drv.execute_script("return window.shown"), time.monotonic()
        time.sleep(seconds)
        c1, s1, t1 = _tree_cpu_s(pid), drv.execute_script("return window.shown"), time.monotonic()
    finally:
        drv.quit()
    return {"cpu_pct": round(100 * (c1 - c0) / (t1 - t0), 1), "painted_per_s": round((s1 - s0) / (t1 - t0), 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="measured seconds per variant (default 30)")
    ap.add_argument("--hz", type=int, default=10, help="frames per second per tile (default 10)")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "view_tiles.json")
    args = ap.parse_args()
    if not (shutil.which("chromium") and shutil.which("chromedriver")):
        print("view_tiles: needs chromium and chromedriver (apt-get install chromium chromium-driver)", file=sys.stderr)
        return 2
    data = json.dumps(frames())
    load_before = os.getloadavg()
    runs = []
    with tempfile.TemporaryDirectory(prefix="ppod_view_tiles_") as tmp:
        for mode in ("img", "canvas", "img", "canvas"):
            page = Path(tmp) / f"{mode}.html"
            page.write_text(PAGE % {"frames": data, "mode": mode, "hz": args.hz})
            r = {"mode": mode, **measure(page, args.seconds)}
            print(f"  {mode}: {r['cpu_pct']} % of a core, {r['painted_per_s']} tiles painted/s", flush=True)
            runs.append(r)
    summary = {m: round(sum(r["cpu_pct"] for r in runs if r["mode"] == m) / 2, 1) for m in ("img", "canvas")}
    report = {
        "tiles": 8,
        "hz_per_tile": args.hz,
        "seconds": args.seconds,
        "runs": runs,
        "cpu_pct_mean": summary,
        "canvas_over_img": round(summary["canvas"] / summary["img"], 3) if summary["img"] else None,
        "load_before": [round(x, 2) for x in load_before],
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "cores": os.cpu_count(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps({k: report[k] for k in ("cpu_pct_mean", "canvas_over_img", "load_before", "load_after")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
