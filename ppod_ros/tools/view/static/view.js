// ppod view: the page. One WebSocket to the `ppod view` process (JSON state + binary JPEG frames);
// the curves are drawn with uPlot, served from the package like everything else here.
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  const FRAME_HEADER = 15; // <B H I i I: kind, slot, seq, episode uid, t
  const STALE_S = 3.0; // a tile older than this is greyed out
  const SILENT_S = 5.0; // a node unheard for longer is named silent; the replay node's badges are dimmed
  const MAX_POINTS = 3600;
  const COLORS = ["#1e6fd9", "#c0392b", "#2e8b57", "#8e44ad", "#d35400", "#16a085", "#7f8c8d"];
  const view = (window.ppodView = {
    connected: false, selected: null, client: null, framesShown: 0, keysSent: 0, states: 0,
    bindings: { i: 1, o: 1, u: 1, j: 1, l: 1, k: 1, " ": 1, ",": 1, ".": 1, m: 1 },
  });
  const tiles = new Map();
  let ws = null;
  let backoff = 500;
  let lastKey = { k: null, at: 0 };
  let lastGraph = "";
  let drivable = [];

  // -- connection -------------------------------------------------------------------------------
  function setConn(on) {
    view.connected = on;
    const el = $("conn");
    el.textContent = on ? "connected" : "disconnected: reconnecting";
    el.className = "pill " + (on ? "on" : "off");
    el.dataset.state = on ? "connected" : "disconnected";
  }
  function connect() {
    const proto = location.protocol === "https:" ? "wss" : "ws";
    ws = new WebSocket(`${proto}://${location.host}/ws`);
    ws.binaryType = "arraybuffer";
    ws.onopen = () => { setConn(true); backoff = 500; };
    ws.onclose = () => {
      setConn(false);
      setTimeout(connect, backoff);
      backoff = Math.min(backoff * 2, 4000);
    };
    ws.onerror = () => ws.close();
    ws.onmessage = (ev) => {
      if (typeof ev.data === "string") onText(JSON.parse(ev.data));
      else onFrame(ev.data);
    };
  }
  function send(obj) {
    if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(obj));
  }
  // The heartbeat: a held tele-op command stops when the server has not heard from this page for
  // HOLD_TIMEOUT (1.5 s, ppod_ros/tools/view/model.py), so a connection that dies without a close
  // stops the robot. A hidden page sends none (it released its slots when it was hidden).
  const ALIVE_MS = 250;
  setInterval(() => { if (!document.hidden) send({ type: "alive" }); }, ALIVE_MS);
  function say(text) { $("message").textContent = text; }
  const shown = new WeakMap(); // element -> the text / html / attribute values last written
  function setText(el, text) {
    const m = shown.get(el) || {};
    if (m.text !== text) { el.textContent = text; m.text = text; shown.set(el, m); }
  }
  function setHTML(el, html) {
    const m = shown.get(el) || {};
    if (m.html !== html) { el.innerHTML = html; m.html = html; shown.set(el, m); }
  }
  // names from the ROS graph are not trusted markup (a DDS participant that is no ROS node need not follow ROS naming)
  const esc = (s) => String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
  function setAttr(el, name, value) {
    if (el.getAttribute(name) !== value) el.setAttribute(name, value);
  }

  // -- tiles ---------------------------------------------------------------------------------------
  function tile(slot) {
    let t = tiles.get(slot);
    if (t) return t;
    const el = document.createElement("div");
    el.className = "tile";
    el.dataset.slot = slot;
    el.dataset.frames = "0";
    el.innerHTML =
      `<canvas class="cam" width="64" height="64" hidden></canvas><canvas class="states" width="150" height="150" hidden></canvas>` +
      `<div class="cap"><b>${esc(view.prefix || "env")}${slot}</b><span class="badge" data-source="">—</span>` +
      `<span class="hz"></span></div><div class="ep"></div>`;
    el.addEventListener("click", () => select(slot));
    t = { el, cam: el.querySelector("canvas.cam"), canvas: el.querySelector("canvas.states"), badge: el.querySelector(".badge"),
          ep: el.querySelector(".ep"), hz: el.querySelector(".hz"), frames: 0, arrived: 0, decoded: 0, pending: null };
    tiles.set(slot, t);
    const all = [...tiles.keys()].sort((a, b) => a - b);
    const after = all.indexOf(slot) + 1 < all.length ? tiles.get(all[all.indexOf(slot) + 1]).el : null;
    $("tiles").insertBefore(el, after);
    return t;
  }
  function select(slot) {
    view.selected = slot;
    for (const [k, t] of tiles) if (t.el.classList.contains("selected") !== (k === slot)) t.el.classList.toggle("selected", k === slot);
    setText($("drive-slot"), `${view.prefix || "env"}${slot}`);
    setText($("drive-note"), drivable.includes(slot) ? "" : "(not a realtime sim_node slot: keys are refused)");
  }
  // Camera frames are decoded off the main thread (createImageBitmap) and painted on the tile's
  // canvas once per animation frame, the newest decoded frame per tile only; a hidden page does
  // neither. A bare page of 8 such tiles takes about half the CPU of an <img> per frame
  // (bench/view_tiles.py, docs/view.md).
  let painting = 0;
  function onFrame(buf) {
    if (buf.byteLength <= FRAME_HEADER) return;
    const dv = new DataView(buf);
    if (dv.getUint8(0) !== 1) return;
    const slot = dv.getUint16(1, true);
    const meta = { seq: dv.getUint32(3, true), episode: dv.getInt32(7, true), t: dv.getUint32(11, true) };
    const t = tile(slot);
    if (document.hidden) return; // nobody looks: neither decode nor paint
    const n = ++t.arrived; // arrival order (a restarted sim starts its seq again)
    createImageBitmap(new Blob([new Uint8Array(buf, FRAME_HEADER)], { type: "image/jpeg" })).then((bm) => {
      if (n < t.decoded) { bm.close(); return; } // a later frame of this tile is decoded already
      t.decoded = n;
      if (t.pending) t.pending.bm.close();
      t.pending = { bm, meta };
      if (!painting) painting = requestAnimationFrame(paint);
    }, () => {}); // a frame that does not decode is skipped
  }
  function paint() {
    painting = 0;
    for (const t of tiles.values()) {
      if (!t.pending) continue;
      const { bm, meta } = t.pending;
      t.pending = null;
      if (t.cam.width !== bm.width || t.cam.height !== bm.height) { t.cam.width = bm.width; t.cam.height = bm.height; }
      t.cam.getContext("2d").drawImage(bm, 0, 0);
      bm.close();
      t.cam.hidden = false;
      t.canvas.hidden = true;
      t.frames += 1;
      t.el.dataset.frames = String(t.frames);
      t.el.dataset.seq = String(meta.seq);
      t.el.dataset.frameEpisode = String(meta.episode);
      t.el.dataset.frameT = String(meta.t);
      view.framesShown += 1;
    }
  }
  function drawStates(t, states) {
    // vector tasks: each state dimension as a line over the last steps, scaled to the tile
    t.cam.hidden = true;
    t.canvas.hidden = false;
    const c = t.canvas, g = c.getContext("2d");
    g.fillStyle = "#111"; g.fillRect(0, 0, c.width, c.height);
    if (!states.length) return;
    const dims = states[states.length - 1].length;
    let lo = Infinity, hi = -Infinity;
    for (const s of states) for (const v of s) if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    if (!(hi > lo)) { hi = lo + 1; }
    for (let d = 0; d < dims; d++) {
      g.strokeStyle = COLORS[d % COLORS.length]; g.beginPath();
      states.forEach((s, i) => {
        const x = (i / Math.max(states.length - 1, 1)) * c.width;
        const y = c.height - ((s[d] - lo) / (hi - lo)) * (c.height - 4) - 2;
        if (i === 0) g.moveTo(x, y); else g.lineTo(x, y);
      });
      g.stroke();
    }
    t.frames += 1;
    t.el.dataset.frames = String(t.frames);
  }

  // -- charts --------------------------------------------------------------------------------------
  const charts = [
    { id: "chart-success", title: "success rate, mean return (replay_node)", match: (n) => n === "success_rate" || n === "mean_return" },
    { id: "chart-fps", title: "learner frames/s", match: (n) => n === "fps" },
    { id: "chart-schedule", title: "rho, phi (left); |D_R|, |D_V| (right)", match: (n) => ["rho", "phi", "dr_size", "dv_size"].includes(n),
      scale: (n) => (n.endsWith("_size") ? "n" : "y") },
    { id: "chart-loss", title: "losses (learner)", match: (n) => n.startsWith("loss/") },
  ].map((c) => ({ ...c, rows: new Map(), names: [], plot: null, points: 0 }));

  function resetCharts() {
    for (const c of charts) {
      c.rows.clear(); c.points = 0;
      if (c.plot) { c.plot.destroy(); c.plot = null; }
      c.names = [];
      $(c.id).dataset.points = "0";
    }
  }
  function addCurves(curves) {
    for (const [name, [ts, vs]] of Object.entries(curves)) {
      const c = charts.find((ch) => ch.match(name));
      if (!c) continue;
      if (!c.names.includes(name)) {
        c.names.push(name); c.names.sort();
        if (c.plot) { c.plot.destroy(); c.plot = null; }
      }
      ts.forEach((t, i) => {
        let row = c.rows.get(t);
        if (!row) { row = {}; c.rows.set(t, row); }
        row[name] = vs[i];
        c.points += 1;
      });
      c.dirty = true;
    }
    for (const c of charts) if (c.dirty) { c.dirty = false; draw(c); }
  }
  function draw(c) {
    let times = [...c.rows.keys()].sort((a, b) => a - b);
    if (times.length > MAX_POINTS) {
      for (const t of times.slice(0, times.length - MAX_POINTS)) c.rows.delete(t);
      times = times.slice(times.length - MAX_POINTS);
    }
    const data = [times].concat(c.names.map((n) => times.map((t) => (n in c.rows.get(t) ? c.rows.get(t)[n] : null))));
    const el = $(c.id);
    if (!c.plot) {
      const scale = c.scale || (() => "y");
      const axes = [{}, { scale: "y" }];
      if (c.names.some((n) => scale(n) === "n")) axes.push({ scale: "n", side: 1, grid: { show: false } });
      c.plot = new uPlot({
        title: c.title, width: Math.max(el.clientWidth, 300), height: 190,
        scales: { x: { time: true } },
        series: [{}].concat(c.names.map((n, i) => ({ label: n, stroke: COLORS[i % COLORS.length], scale: scale(n), spanGaps: true, width: 1.5 }))),
        axes,
      }, data, el);
    } else {
      c.plot.setData(data);
    }
    el.dataset.points = String(c.points);
  }

  // -- state ---------------------------------------------------------------------------------------
  function fmt(v, d = 3) {
    if (v === null || v === undefined) return "—";
    return Number.isInteger(v) ? String(v) : Number(v).toPrecision(d);
  }
  function onText(msg) {
    if (msg.type === "hello") {
      view.client = msg.client;
      view.prefix = (msg.info && msg.info.slot_prefix) || "env";
      resetCharts();
      const w = msg.info && msg.info.host_warning;
      $("warning").hidden = !w;
      if (w) $("warning").textContent = "served beyond this machine: anyone on the network can drive the robot";
      return;
    }
    if (msg.type === "error" || msg.type === "ok") { say(msg.text); return; }
    if (msg.type !== "state") return;
    view.states += 1;
    render(msg);
  }
  function render(st) {
    const L = st.learner || {};
    const silent = Object.entries(st.nodes || {}).filter(([, d]) => d.age > SILENT_S).map(([n, d]) => `${n} silent ${d.age}s`);
    setText($("summary"),
      (L.frames !== undefined ? `frames ${fmt(L.frames)} · ${fmt(L.fps)} fps · updates ${fmt(L.updates)}` : "no learner_node /diagnostics") +
      (silent.length ? " · " + silent.join(", ") : ""));
    drivable = (st.teleop && st.teleop.drivable) || [];
    if (st.teleop && st.teleop.keys) view.bindings = st.teleop.keys;
    const slots = new Set([...Object.keys(st.tiles || {}), ...Object.keys(st.badges || {})].map(Number).concat(drivable));
    for (const slot of [...slots].sort((a, b) => a - b)) {
      const t = tile(slot);
      const b = (st.badges || {})[slot];
      const info = (st.tiles || {})[slot];
      setText(t.badge, b ? b.label : "—");
      setAttr(t.badge, "data-source", b ? b.source : "");
      setAttr(t.badge, "data-episode", b && b.episode !== null ? String(b.episode) : "");
      // the replay node fell silent: its badges are its last word, not what the slots play now
      const unheard = b && typeof st.badges_age === "number" && st.badges_age > SILENT_S;
      setAttr(t.badge, "data-stale", unheard ? "1" : "");
      setAttr(t.badge, "title", !b ? "no replay_node /diagnostics for this slot" :
        unheard ? `replay_node silent ${st.badges_age}s: the slot's source when last heard` : `replay_node: slot state ${b.state}`);
      setText(t.ep, b && b.episode !== null ? `ep ${b.episode} · t ${b.t}` : info && info.seq ? `ep ${info.episode} · t ${info.t}` : "");
      setText(t.hz, info && info.seq ? `${fmt(info.hz, 2)} Hz` : "");
      const stale = !info || info.age === null || info.age > STALE_S;
      if (t.el.classList.contains("stale") !== stale) t.el.classList.toggle("stale", stale);
      setAttr(t.el, "title", drivable.includes(slot) ? "realtime: click, then drive with the keys" : "");
      if (info && info.kind === "state" && info.states && info.seq !== t.stateSeq) {
        t.stateSeq = info.seq;
        drawStates(t, info.states);
      }
    }
    const hint = Object.keys(st.tiles || {}).length ? "" :
      "No camera frames yet: start the sim_node with ros.preview_hz > 0 (e.g. `ppod launch CONFIG --set ros.preview_hz=10`) or run `ppod view --camera raw`.";
    setText($("tiles-hint"), hint);
    renderSchedule(st.schedule || {}, st.dv_priorities || []);
    if (st.curves) addCurves(st.curves);
    renderCapture(st.capture || {});
    renderGraph(st.graph || {});
    if (view.selected !== null) select(view.selected);
  }
  function renderSchedule(s, pr) {
    const rows = [
      ["rho / phi", `${fmt(s.rho)} / ${fmt(s.phi)}`],
      ["|D_R| / capacity", `${fmt(s.dr_size)} / ${fmt(s.dr_capacity)} (demos ${fmt(s.n_demos)})`],
      ["|D_V| / capacity", `${fmt(s.dv_size)} / ${fmt(s.dv_capacity)}`],
      ["successes added to D_R", fmt(s.n_successes)],
      ["success rate / mean return", `${fmt(s.success_rate)} / ${fmt(s.mean_return)}`],
      ["episodes live / D_R / D_V", `${fmt(s.episodes_live)} / ${fmt(s.episodes_dr)} / ${fmt(s.episodes_dv)}`],
    ];
    setHTML($("schedule"), rows.map(([k, v]) => `<tr><td>${k}</td><td>${v}</td></tr>`).join(""));
    setText($("dv-count"), pr.length ? `(${pr.length} entries, p_i = max_t V(s_t))` : "(empty)");
    const c = $("dv"), g = c.getContext("2d");
    const key = JSON.stringify(pr);
    if (c.dataset.drawn === key) return; // unchanged: no redraw
    c.dataset.drawn = key;
    g.clearRect(0, 0, c.width, c.height);
    const vals = pr.filter((p) => p !== null);
    if (!vals.length) return;
    const lo = Math.min(0, ...vals), hi = Math.max(...vals, lo + 1e-9);
    const w = c.width / pr.length;
    pr.forEach((p, i) => {
      if (p === null) return;
      const h = ((p - lo) / (hi - lo)) * (c.height - 2);
      g.fillStyle = "#c0392b";
      g.fillRect(i * w + 1, c.height - h, Math.max(w - 2, 1), h);
    });
  }
  function renderCapture(cap) {
    const on = cap.enabled;
    setText($("cap-state"), !on ? "capture off: run ppod view --config CONFIG --out DIR" :
      cap.state === "starting" ? `starting a capture on ${view.prefix || "env"}${cap.slot}…` :
      cap.state === "running" ? `recording ${view.prefix || "env"}${cap.slot} (${cap.session_state}, t ${fmt(cap.t)})` :
      cap.state === "review" ? `review: ${cap.episode && cap.episode.steps !== undefined ? cap.episode.steps + " steps, return " + fmt(cap.episode["return"]) + (cap.episode.success ? ", success" : ", failure") : ""}` :
      `idle (kept ${cap.kept ? cap.kept.length : 0}) → ${cap.out_dir || ""}`);
    setAttr($("cap-state"), "data-state", cap.state || "off");
    $("cap-start").disabled = !on || cap.state !== "idle";
    $("cap-stop").disabled = !on || cap.state !== "running";
    $("cap-keep").disabled = !on || cap.state !== "review";
    $("cap-discard").disabled = !on || cap.state !== "review";
    setText($("cap-log"), (cap.log || []).join("\n"));
  }
  function renderGraph(g) {
    const key = JSON.stringify([g.nodes, g.topics, g.probe, g.probe_hz]);
    if (key === lastGraph) return;
    lastGraph = key;
    $("nodes").innerHTML = (g.nodes || []).map((n) => `<li>${esc(n)}</li>`).join("");
    const body = $("topics").querySelector("tbody");
    body.innerHTML = "";
    for (const t of g.topics || []) {
      const tr = document.createElement("tr");
      const probed = t.name === g.probe;
      tr.className = probed ? "probe" : "";
      tr.innerHTML = `<td>${esc(t.name)}</td><td>${esc(t.types.join(", "))}</td><td>${esc(t.publishers)}</td><td>${esc(t.subscribers)}</td>` +
        `<td>${probed ? (g.probe_hz === null ? "…" : fmt(g.probe_hz, 3)) : ""}</td>`;
      tr.addEventListener("click", () => send({ type: "probe", topic: probed ? null : t.name }));
      body.appendChild(tr);
    }
  }

  // -- input -----------------------------------------------------------------------------------------
  function sendKey(k) {
    if (view.selected === null) { say("click a slot first"); return; }
    const now = performance.now();
    if (k === lastKey.k && now - lastKey.at < 100) return; // auto-repeat of a held key: the command holds anyway
    lastKey = { k, at: now };
    send({ type: "key", slot: view.selected, key: k });
    view.keysSent += 1;
  }
  document.addEventListener("keydown", (e) => {
    if (e.ctrlKey || e.metaKey || e.altKey || (e.target && e.target.tagName === "INPUT")) return;
    const k = e.key.length === 1 ? e.key.toLowerCase() : "";
    if (!(k in view.bindings)) return;
    e.preventDefault();
    sendKey(k);
  });
  for (const b of document.querySelectorAll("#pad button")) {
    b.addEventListener("click", () => { lastKey = { k: null, at: 0 }; sendKey(b.dataset.key); });
  }
  document.addEventListener("visibilitychange", () => { if (document.hidden) send({ type: "release" }); });
  for (const action of ["start", "stop", "keep", "discard"]) {
    $(`cap-${action}`).addEventListener("click", () => {
      if (action === "start" && view.selected === null) { say("click a realtime slot first"); return; }
      send({ type: "capture", action, slot: view.selected });
    });
  }
  setConn(false);
  $("conn").dataset.state = "connecting";
  connect();
})();
