// The PIKE operator dashboard: follows WS /api/v1/events and draws the building live.
//
// One socket at a time: every connect() bumps a generation number, detaches the old socket's
// handlers before closing it, and each handler ignores events of an older generation (so an
// old socket's close can never schedule a reconnect that kills the live one). The key goes in
// the socket's first message and in Authorization headers, never in a URL.
//
// Map frame: the merged building map's (the root place's) frame, metres, x east, y north.
// An agent's pose is in its place's frame; the building map says where each place's frame
// lies (GET /api/v1/map "places"), so building pose = place offset + pose.
"use strict";

(() => {
  const API = "/api/v1";
  const BACKOFF_MIN_MS = 500;
  const BACKOFF_MAX_MS = 10000;
  const MAP_REFRESH_MS = 1000;   // at most one building-map fetch a second
  const TRAIL_POINTS = 40;
  const TRAIL_STEP_M = 0.05;
  const TRAIL_JUMP_M = 1.0;      // farther than a robot goes between two reports
  const LOG_LINES = 200;
  const REFUSED_CODES = new Set([4401, 4403]);

  const $ = (id) => document.getElementById(id);
  const el = (tag, attrs = {}, text) => {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    return e;
  };

  // ---- state ---------------------------------------------------------------------------
  const model = {
    agents: new Map(), places: new Map(), gateways: new Map(), leases: new Map(),
    connected: new Set(),
  };
  const building = { meta: null, offsets: new Map(), picture: null, version: 0 };
  const extents = new Map();   // place id -> {version, x0, y0, x1, y1} in the place's frame
  const trails = new Map();    // agent id -> [[x, y], ...] in the building frame
  const goals = new Map();     // agent id -> the place it was ordered to (seen by this page)
  const view = { k: 20, tx: 0, ty: 0, fitted: false, touched: false };
  const stats = { draws: 0, buildingDraws: 0, lastMs: 0, totalMs: 0, maxMs: 0, sockets: 0,
                  mapFetches: 0 };
  let key = sessionStorage.getItem("pikeOperatorKey") || "";

  // ---- connection ----------------------------------------------------------------------
  const conn = { gen: 0, socket: null, retry: null, backoff: BACKOFF_MIN_MS, live: false };

  function setConnection(stateName, text) {
    document.body.dataset.connection = stateName;
    $("connection").textContent = text;
  }

  function dropSocket() {
    clearTimeout(conn.retry);
    conn.retry = null;
    const old = conn.socket;
    conn.socket = null;
    if (old) {
      old.onopen = old.onmessage = old.onclose = old.onerror = null;
      old.close(1000, "replaced");
    }
  }

  function connect() {
    dropSocket();
    const gen = ++conn.gen;
    conn.live = false;
    if (!key) { setConnection("lost", "not connected: enter the operator key"); return; }
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const ws = new WebSocket(`${scheme}://${location.host}${API}/events`);
    stats.sockets += 1;
    conn.socket = ws;
    ws.onopen = () => {
      if (gen !== conn.gen) return;
      ws.send(JSON.stringify({ type: "auth", token: key }));
    };
    ws.onmessage = (e) => {
      if (gen !== conn.gen) return;
      let msg;
      try { msg = JSON.parse(e.data); } catch { return; }
      if (msg.type === "snapshot" && !conn.live) {
        conn.live = true;
        conn.backoff = BACKOFF_MIN_MS;
        setConnection("live", "live");
        log("connected");
      }
      apply(msg);
    };
    ws.onclose = (e) => {
      if (gen !== conn.gen) return;
      conn.socket = null;
      const wasLive = conn.live;
      conn.live = false;
      if (REFUSED_CODES.has(e.code)) {
        const why = e.code === 4403 ? "this key may not watch the fleet" : "operator key refused";
        setConnection("refused", `${why}: enter the operator key`);
        log(why, true);
        return;  // no retry with a refused key: wait for a new one
      }
      const wait = Math.round(conn.backoff * (0.8 + 0.4 * Math.random()));
      conn.backoff = Math.min(conn.backoff * 2, BACKOFF_MAX_MS);
      setConnection("lost", `server lost, retrying in ${(wait / 1000).toFixed(1)} s`);
      if (wasLive) log("server lost", true);
      conn.retry = setTimeout(() => { if (gen === conn.gen) connect(); }, wait);
    };
  }

  // ---- REST ----------------------------------------------------------------------------
  async function api(method, path, body) {
    const headers = { Authorization: "Bearer " + key };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    const r = await fetch(API + path, {
      method, headers, body: body === undefined ? undefined : JSON.stringify(body),
    });
    const type = r.headers.get("content-type") || "";
    const data = type.includes("json") ? await r.json().catch(() => null) : null;
    if (!r.ok) {
      const detail = data && (data.detail || data.code) ? `${data.detail || data.code}` : "";
      throw new Error(`${r.status}${detail ? ": " + detail : ""}`);
    }
    return data;
  }

  function showResult(node, ok, text) {
    node.textContent = text;
    node.className = "result " + (ok ? "ok" : "error");
  }

  async function command(agentId, cmd, resultNode) {
    const target = agentId === null ? "all agents" : agentName(agentId);
    if (cmd === "halt" && !window.confirm(`Halt ${target}? It stops, releases everything ` +
                                          "and ends its mode.")) {
      showResult(resultNode, true, "halt cancelled");
      return;
    }
    showResult(resultNode, true, `${cmd} …`);
    try {
      const path = agentId === null ? "/commands" : `/agents/${agentId}/commands`;
      const res = await api("POST", path, { command: cmd });
      const n = agentId === null ? res.agents.length : 1;
      const state = agentId === null ? "" : ` (${res.state})`;
      showResult(resultNode, true, `${cmd}: done${state}${agentId === null ? `, ${n} agents` : ""}`);
      log(`${cmd} ${target}: accepted`);
    } catch (err) {
      showResult(resultNode, false, `${cmd} failed: ${err.message}`);
      log(`${cmd} ${target} failed: ${err.message}`, true);
    }
  }

  async function order(agentId, mode, goal, resultNode) {
    const body = { mode };
    if (goal) body.goal = Number.isInteger(Number(goal)) ? Number(goal) : goal;
    showResult(resultNode, true, `${mode} …`);
    try {
      const res = await api("POST", `/agents/${agentId}/orders`, body);
      const to = res.goal_name ? ` ${res.goal_name}` : "";
      showResult(resultNode, true, `order ${mode}${to}: accepted`);
      log(`order ${agentName(agentId)}: ${mode}${to}`);
    } catch (err) {
      showResult(resultNode, false, `order failed: ${err.message}`);
    }
  }

  // ---- events --------------------------------------------------------------------------
  const agentName = (id) => (model.agents.get(id) || { name: `#${id}` }).name;
  const placeName = (id) => (id === null || id === undefined ? "-"
    : (model.places.get(id) || { name: `#${id}` }).name);
  const leaseOf = (kind, id, fallback) => {
    const l = model.leases.get(`${kind}:${id}`);
    if (l !== undefined) return l.holder === null ? null : l;
    return fallback || null;
  };
  const fault = (a) => (a.status && a.status.fault ? String(a.status.fault) : "");

  function noteAgent(before, a) {
    if (!before) { log(`agent ${a.name} registered`); return; }
    if (before.state !== a.state) log(`${a.name} is ${a.state}`, a.state === "lost");
    if (before.mode !== a.mode) log(`${a.name} ${a.mode}`);
    if (before.place_id !== a.place_id && a.place_id !== null) {
      log(`${a.name} in ${placeName(a.place_id)}`);
    }
    if (fault(before) !== fault(a) && fault(a)) log(`${a.name} fault: ${fault(a)}`, true);
  }

  let lastSnapshotKey = "";

  function apply(msg) {
    switch (msg.type) {
      case "snapshot": {
        model.agents = new Map(msg.agents.map((a) => [a.id, a]));
        model.places = new Map(msg.places.map((p) => [p.id, p]));
        model.gateways = new Map(msg.gateways.map((g) => [g.id, g]));
        derived.clear();
        model.leases = new Map(msg.leases.map((l) => [`${l.kind}:${l.resource_id}`, l]));
        model.connected = new Set(msg.connected || []);
        // a snapshot lists only live leases: forget the fallbacks of places and gateways
        for (const p of model.places.values()) {
          if (!model.leases.has(`place:${p.id}`)) model.leases.set(`place:${p.id}`, { holder: null });
        }
        for (const g of model.gateways.values()) {
          if (!model.leases.has(`gateway:${g.id}`)) {
            model.leases.set(`gateway:${g.id}`, { holder: null });
          }
        }
        for (const a of model.agents.values()) addTrailPoint(a);
        // a resync snapshot (every few seconds when quiet) redraws the building only if
        // something in it changed
        const key = JSON.stringify([msg.places, msg.gateways, msg.leases]);
        if (key !== lastSnapshotKey) { lastSnapshotKey = key; staticChanged(); }
        refreshBuilding();
        break;
      }
      case "agent": {
        const before = model.agents.get(msg.agent.id);
        model.agents.set(msg.agent.id, msg.agent);
        noteAgent(before, msg.agent);
        addTrailPoint(msg.agent);
        if (goals.get(msg.agent.id) === msg.agent.place_id) goals.delete(msg.agent.id);
        break;
      }
      case "place": {
        if (!model.places.has(msg.place.id)) log(`new place ${msg.place.name}`);
        model.places.set(msg.place.id, msg.place);
        break;
      }
      case "gateway": {
        const before = model.gateways.get(msg.gateway.id);
        model.gateways.set(msg.gateway.id, msg.gateway);
        derived.clear();
        if (msg.event === "failed") {
          log(`gateway ${msg.gateway.id}: ${agentName(msg.agent_id)} could not cross: ` +
              msg.reason, true);
        } else if (msg.event === "cleared") {
          log(`gateway ${msg.gateway.id}: failed crossings cleared`);
        }
        if (!before) log(`gateway ${msg.gateway.id} found in ${placeName(msg.gateway.place_a)}`);
        else if (before.place_b === null && msg.gateway.place_b !== null) {
          log(`gateway ${msg.gateway.id} links ${placeName(msg.gateway.place_a)} – ` +
              placeName(msg.gateway.place_b));
          refreshBuilding();
        }
        break;
      }
      case "lease": {
        const k = `${msg.kind}:${msg.resource_id}`;
        model.leases.set(k, msg);
        const what = msg.kind === "place" ? `token of ${placeName(msg.resource_id)}`
          : `gateway ${msg.resource_id}`;
        if (msg.event === "granted") log(`${what} to ${agentName(msg.holder)}`);
        else if (msg.event === "released") log(`${what} released`);
        break;
      }
      case "map_updated": {
        const p = model.places.get(msg.place_id);
        if (p) p.latest_version = msg.version;
        log(`map of ${placeName(msg.place_id)}: version ${msg.version}` +
            (msg.author ? ` by ${agentName(msg.author)}` : ""));
        refreshBuilding();
        if (selectedPlace === msg.place_id) showPlace(msg.place_id);
        break;
      }
      case "command": {
        const a = model.agents.get(msg.agent_id);
        if (a) { a.commanded = msg.state; if (a.state !== "lost") a.state = msg.state; }
        log(`command ${msg.command} → ${msg.name || agentName(msg.agent_id)}`);
        break;
      }
      case "order": {
        if (msg.mode === "navigate" && msg.goal) goals.set(msg.agent_id, msg.goal);
        else goals.delete(msg.agent_id);
        log(`order ${msg.mode}${msg.goal_name ? " " + msg.goal_name : ""} → ` +
            (msg.name || agentName(msg.agent_id)));
        break;
      }
      default: break;
    }
    if (msg.type !== "agent" && msg.type !== "snapshot") staticChanged();
    scheduleDraw();
    schedulePanels();
  }

  // ---- the building map ----------------------------------------------------------------
  let mapFetch = null;       // the fetch in flight
  let mapTimer = null;
  let mapLast = 0;
  let mapKey = "";           // what the building map shown was made from

  // the building map changes with a new map version or a newly linked doorway
  const buildingKey = () => [...model.places.values()].map((p) => `${p.id}:${p.latest_version}`)
    .concat([...model.gateways.values()].map((g) => `g${g.id}:${g.place_b}:${g.x_b}:${g.y_b}`))
    .join(",");

  function refreshBuilding() {
    const anyMap = [...model.places.values()].some((p) => p.latest_version);
    if (!anyMap) return;  // GET /map is 404 until some place has a map
    if (mapFetch || mapTimer || buildingKey() === mapKey) return;  // (re-checked after a fetch)
    const wait = Math.max(0, mapLast + MAP_REFRESH_MS - performance.now());
    mapTimer = setTimeout(() => { mapTimer = null; fetchBuilding(); }, wait);
  }

  async function fetchBuilding() {
    const gen = conn.gen;
    mapLast = performance.now();
    mapKey = buildingKey();
    mapFetch = api("GET", "/map");
    try {
      const m = await mapFetch;
      stats.mapFetches += 1;
      if (gen === conn.gen) showBuilding(m);
    } catch (err) {
      mapKey = "";  // try again on the next change
      log(`building map: ${err.message}`, true);
    } finally {
      mapFetch = null;
    }
    refreshBuilding();  // changes that came in meanwhile
  }

  function showBuilding(m) {
    building.meta = { ox: m.origin[0], oy: m.origin[1], res: m.resolution,
                      w: m.width, h: m.height };
    building.offsets = new Map(m.places.map((p) => [p.place_id, { x: p.x, y: p.y }]));
    derived.clear();
    building.picture = gridCanvas(m.data, m.width, m.height);
    building.version += 1;
    staticChanged();
    for (const p of m.places) fetchExtent(p.place_id, p.version);
    $("map-info").textContent = `${m.width} × ${m.height} cells · ${m.places.length} places`;
    if (!view.touched) fit();
    scheduleDraw();
  }

  // free white, wall dark, unknown grey (nav_msgs: 0, 100, -1), north up
  function gridCanvas(b64, w, h) {
    const raw = atob(b64);
    const canvas = document.createElement("canvas");
    canvas.width = w; canvas.height = h;
    const ctx = canvas.getContext("2d");
    const img = ctx.createImageData(w, h);
    const px = img.data;
    for (let r = 0; r < h; r++) {
      const src = r * w;
      const dst = (h - 1 - r) * w;
      for (let c = 0; c < w; c++) {
        const v = raw.charCodeAt(src + c);  // int8 as a byte: 0 free, 100 wall, 255 unknown
        const i = (dst + c) * 4;
        const g = v === 0 ? 255 : v === 100 ? 40 : 196;
        px[i] = g; px[i + 1] = g; px[i + 2] = v === 255 ? 204 : g; px[i + 3] = 255;
      }
    }
    ctx.putImageData(img, 0, 0);
    return canvas;
  }

  const extentQueue = [];
  let extentBusy = 0;

  function fetchExtent(pid, version) {
    const have = extents.get(pid);
    if (have && have.version >= version) return;
    extents.set(pid, { ...(have || {}), version, pending: true });
    extentQueue.push(pid);
    pumpExtents();
  }

  function pumpExtents() {
    while (extentBusy < 4 && extentQueue.length) {
      const pid = extentQueue.shift();
      extentBusy += 1;
      api("GET", `/places/${pid}/maps`).then((versions) => {
        const v = versions[versions.length - 1];
        if (v) {
          extents.set(pid, { version: v.version, history: versions,
            x0: v.origin[0], y0: v.origin[1],
            x1: v.origin[0] + v.width * v.resolution, y1: v.origin[1] + v.height * v.resolution });
        }
        staticChanged();
        scheduleDraw();
      }).catch((err) => log(`maps of ${placeName(pid)}: ${err.message}`, true))
        .finally(() => { extentBusy -= 1; pumpExtents(); });
    }
  }

  // Where a place's frame lies in the building's: from the building map, or (a place being
  // mapped, with no map version yet) through a linked doorway from a place on it, as the
  // server will merge it (a point in place_a's frame = the point in place_b's + (x - x_b,
  // y - y_b)). Worked out once per building map and set of doorways.
  const derived = new Map();
  function offsetOf(pid) {
    const off = building.offsets.get(pid);
    if (off) return off;
    if (derived.has(pid)) return derived.get(pid);
    let found = null;
    for (const g of model.gateways.values()) {
      if (g.place_b === null || g.x_b === null || g.y_b === null) continue;
      const dx = g.x - g.x_b, dy = g.y - g.y_b;
      const a = building.offsets.get(g.place_a), b = building.offsets.get(g.place_b);
      if (g.place_b === pid && a) { found = { x: a.x + dx, y: a.y + dy }; break; }
      if (g.place_a === pid && b) { found = { x: b.x - dx, y: b.y - dy }; break; }
    }
    derived.set(pid, found);
    return found;
  }

  function agentPose(a) {
    if (a.x === null || a.y === null) return null;
    const off = a.place_id === null ? { x: 0, y: 0 } : offsetOf(a.place_id);
    if (!off) return null;  // its place is not on the building map (yet)
    return { x: off.x + a.x, y: off.y + a.y, theta: a.theta || 0 };
  }

  function addTrailPoint(a) {
    const p = agentPose(a);
    if (!p) return;
    const t = trails.get(a.id) || [];
    const last = t[t.length - 1];
    const step = last ? Math.hypot(last[0] - p.x, last[1] - p.y) : Infinity;
    if (last && step > TRAIL_JUMP_M) t.length = 0;  // a new place's frame, not a drive
    if (step >= TRAIL_STEP_M) {
      t.push([p.x, p.y]);
      if (t.length > TRAIL_POINTS) t.shift();
    }
    trails.set(a.id, t);
  }

  // ---- view: pan, zoom, fit ------------------------------------------------------------
  const sx = (x) => x * view.k + view.tx;
  const sy = (y) => -y * view.k + view.ty;

  function bounds() {
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    const take = (x, y) => { x0 = Math.min(x0, x); y0 = Math.min(y0, y);
                             x1 = Math.max(x1, x); y1 = Math.max(y1, y); };
    const m = building.meta;
    if (m) { take(m.ox, m.oy); take(m.ox + m.w * m.res, m.oy + m.h * m.res); }
    for (const a of model.agents.values()) {
      const p = agentPose(a);
      if (p) take(p.x, p.y);
    }
    if (x0 === Infinity) return null;
    return { x0: x0 - 0.5, y0: y0 - 0.5, x1: x1 + 0.5, y1: y1 + 0.5 };
  }

  function fit() {
    const b = bounds();
    const box = { width: screen.w, height: screen.h };
    if (!b || box.width === 0) return;
    view.k = Math.min(box.width / (b.x1 - b.x0), box.height / (b.y1 - b.y0));
    view.tx = (box.width - (b.x1 - b.x0) * view.k) / 2 - b.x0 * view.k;
    view.ty = (box.height - (b.y1 - b.y0) * view.k) / 2 + b.y1 * view.k;
    view.fitted = true;
    scheduleDraw();
  }

  function zoomAt(factor, px, py) {
    const k = Math.min(Math.max(view.k * factor, 2), 400);
    const f = k / view.k;
    view.tx = px - (px - view.tx) * f;
    view.ty = py - (py - view.ty) * f;
    view.k = k;
    view.touched = true;
    scheduleDraw();
  }

  function installPanZoom() {
    const map = $("map");
    let drag = null;
    map.addEventListener("pointerdown", (e) => {
      if (e.button !== 0) return;
      drag = { x: e.clientX, y: e.clientY, tx: view.tx, ty: view.ty, moved: false };
      map.setPointerCapture(e.pointerId);
      map.classList.add("dragging");
    });
    map.addEventListener("pointermove", (e) => {
      if (!drag) {  // hovering: a gateway's state and why, as the map's tooltip
        const box = map.getBoundingClientRect();
        const g = gatewayAt(e.clientX - box.left, e.clientY - box.top);
        const title = g ? gatewayTitle(g) : "";
        if (map.title !== title) map.title = title;
        return;
      }
      const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
      if (Math.abs(dx) + Math.abs(dy) > 3) drag.moved = true;
      view.tx = drag.tx + dx; view.ty = drag.ty + dy;
      if (drag.moved) { view.touched = true; scheduleDraw(); }
    });
    const end = () => { drag = null; map.classList.remove("dragging"); };
    map.addEventListener("pointerup", (e) => {
      if (drag && !drag.moved) {  // a click: the place under it, if any
        const box = map.getBoundingClientRect();
        const pid = placeAt(e.clientX - box.left, e.clientY - box.top);
        const g = picking ? null : gatewayAt(e.clientX - box.left, e.clientY - box.top);
        if (picking) pickGoal(pid);
        else if (g) selectGateway(g.id);
        else if (pid !== null) showPlace(pid);
      }
      end();
    });
    map.addEventListener("pointercancel", end);
    map.addEventListener("wheel", (e) => {
      e.preventDefault();
      const box = map.getBoundingClientRect();
      zoomAt(Math.exp(-e.deltaY * 0.0015), e.clientX - box.left, e.clientY - box.top);
    }, { passive: false });
    const centre = () => { const b = map.getBoundingClientRect(); return [b.width / 2, b.height / 2]; };
    $("zoom-in").onclick = () => zoomAt(1.4, ...centre());
    $("zoom-out").onclick = () => zoomAt(1 / 1.4, ...centre());
    $("fit").onclick = () => { view.touched = false; fit(); };
    const measure = () => {
      const box = map.getBoundingClientRect();
      screen.w = box.width; screen.h = box.height;
      if (!view.touched) fit(); else scheduleDraw();
    };
    new ResizeObserver(measure).observe(map);
    measure();
  }

  // ---- drawing (one frame per animation frame, whatever the event rate) -----------------
  // The picture is one canvas (no DOM work per item: smooth with 50 robots and 100 places).
  // Over it, each robot, place and gateway has a small transparent element carrying the
  // stable hooks (data-agent, data-place, data-gateway) at the same place on screen; they
  // follow the picture at most every HOOK_MS.
  let drawQueued = false;
  function scheduleDraw() {
    if (drawQueued) return;
    drawQueued = true;
    requestAnimationFrame(() => { drawQueued = false; draw(); });
  }

  const css = getComputedStyle(document.documentElement);
  const colour = (name) => css.getPropertyValue(`--${name}`).trim();
  const STATE_COLOURS = Object.fromEntries(
    ["running", "paused", "halted", "lost"].map((s) => [s, colour(s)]));
  const GATEWAY_COLOURS = Object.fromEntries(
    ["unexplored", "reserved", "linked", "impassable"].map((s) => [s, colour(s)]));
  const screen = { w: 0, h: 0 };

  const hooks = { places: new Map(), gateways: new Map(), robots: new Map() };

  function hook(store, id, cls) {
    let h = store.get(id);
    if (!h) {
      h = { node: el("div", { class: `hook ${cls}` }), box: "", seen: false };
      store.set(id, h);
      $("hooks").appendChild(h.node);
    }
    h.seen = true;
    return h;
  }

  function placeHook(h, x, y, w, hgt) {
    const box = `${x.toFixed(1)},${y.toFixed(1)},${w.toFixed(1)},${hgt.toFixed(1)}`;
    if (box === h.box) return;
    h.box = box;
    h.node.style.transform = `translate(${x.toFixed(1)}px,${y.toFixed(1)}px)`;
    h.node.style.width = `${w.toFixed(1)}px`;
    h.node.style.height = `${hgt.toFixed(1)}px`;
  }

  function setData(node, name, value) {
    if (value === null) { if (name in node.dataset) delete node.dataset[name]; return; }
    if (node.dataset[name] !== value) node.dataset[name] = value;
  }

  function sweep(store) {
    for (const [id, h] of store) {
      if (!h.seen) { h.node.remove(); store.delete(id); } else h.seen = false;
    }
  }

  // Text with a white halo, drawn once into a small bitmap and then only copied: stroking
  // glyphs is the dearest thing on a software-rendered canvas.
  const labels = new Map();
  const dpr = () => window.devicePixelRatio || 1;

  function label(ctx, text, x, y, font, fill) {
    const k = `${font}|${fill}|${text}`;
    let b = labels.get(k);
    if (!b) {
      if (labels.size > 2000) labels.clear();
      const scale = dpr();
      const c = document.createElement("canvas");
      const g = c.getContext("2d");
      g.font = font;
      const w = Math.ceil(g.measureText(text).width) + 6;
      const h = parseInt(font.match(/(\d+)px/)[1], 10) + 8;
      c.width = Math.ceil(w * scale); c.height = Math.ceil(h * scale);
      g.scale(scale, scale);
      g.font = font; g.textAlign = "center"; g.textBaseline = "alphabetic";
      g.lineJoin = "round"; g.lineWidth = 3; g.strokeStyle = "#fff"; g.fillStyle = fill;
      g.strokeText(text, w / 2, h - 5);
      g.fillText(text, w / 2, h - 5);
      b = { c, w, h };
      labels.set(k, b);
    }
    ctx.drawImage(b.c, Math.round(x - b.w / 2), Math.round(y - b.h + 5), b.w, b.h);
  }

  // One canvas on the page, opaque, and one off it: the building (map, places, gateways) is
  // drawn off-page only when it or the view changes; each frame with a change copies it onto
  // the page's canvas and draws the robots over it. (Two stacked transparent canvases cost
  // the compositor a blend of both over the whole map in every frame.)
  let staticVersion = 0;
  const staticChanged = () => { staticVersion += 1; };
  const buildingLayer = document.createElement("canvas");
  const MAP_BACKGROUND = colour("map-bg");

  function canvasContext(canvas, options) {
    const scale = dpr();
    const cw = Math.round(screen.w * scale), ch = Math.round(screen.h * scale);
    if (canvas.width !== cw || canvas.height !== ch) { canvas.width = cw; canvas.height = ch; }
    const ctx = canvas.getContext("2d", options);
    ctx.setTransform(scale, 0, 0, scale, 0, 0);
    return ctx;
  }

  // While the view moves (a drag, the wheel, a zoom button) the building layer is not redrawn:
  // the one drawn last is copied scaled and shifted to the new view, and drawn sharp again
  // once the view has been still for SETTLE_MS.
  const SETTLE_MS = 150;
  const layer = { content: "", k: 0, tx: 0, ty: 0 };
  const moving = { key: "", at: -Infinity, timer: null };

  function draw() {
    const t0 = performance.now();
    if (!view.fitted && !view.touched) fit();
    const viewKey = `${view.k},${view.tx},${view.ty}`;
    if (viewKey !== moving.key) { moving.key = viewKey; moving.at = t0; }
    const content = `${screen.w},${screen.h},${staticVersion}`;
    const still = t0 - moving.at >= SETTLE_MS;
    const stale = content !== layer.content || layer.k !== view.k || layer.tx !== view.tx ||
      layer.ty !== view.ty;
    if (stale && (still || content !== layer.content || !layer.k)) {
      Object.assign(layer, { content, k: view.k, tx: view.tx, ty: view.ty });
      const b = canvasContext(buildingLayer);
      b.fillStyle = MAP_BACKGROUND;
      b.fillRect(0, 0, screen.w, screen.h);
      drawBuilding(b);
      stats.buildingDraws += 1;
    } else if (stale && moving.timer === null) {
      moving.timer = setTimeout(() => { moving.timer = null; scheduleDraw(); },
                                SETTLE_MS - (t0 - moving.at) + 1);
    }
    const ctx = canvasContext($("map-canvas"), { alpha: false });
    const scale = dpr();
    if (layer.k === view.k && layer.tx === view.tx && layer.ty === view.ty) {
      ctx.setTransform(1, 0, 0, 1, 0, 0);
      ctx.drawImage(buildingLayer, 0, 0);
    } else {  // the last building layer, moved to this view: screen = layer * f + shift
      const f = view.k / layer.k;
      ctx.fillStyle = MAP_BACKGROUND;
      ctx.fillRect(0, 0, screen.w, screen.h);
      ctx.setTransform(scale * f, 0, 0, scale * f, scale * (view.tx - layer.tx * f),
                       scale * (view.ty - layer.ty * f));
      ctx.drawImage(buildingLayer, 0, 0, screen.w, screen.h);
    }
    ctx.setTransform(scale, 0, 0, scale, 0, 0);
    drawRobots(ctx);
    const ms = performance.now() - t0;
    stats.draws += 1; stats.lastMs = ms; stats.totalMs += ms; stats.maxMs = Math.max(stats.maxMs, ms);
  }

  // The building layer: the map picture, the places' outlines and names, the doorways. What
  // each item is and where it lies on screen is worked out once (the marks) for both the
  // drawing and the hooks; the hooks follow at most every HOOK_MS.
  function drawBuilding(ctx) {
    const m = building.meta;
    if (m && building.picture) {
      const b = pictureBox();
      ctx.imageSmoothingEnabled = false;
      ctx.drawImage(building.picture, b.x, b.y, b.w, b.h);
    }
    drawPlaces(ctx, placeMarks());
    drawGateways(ctx, gatewayMarks());
  }

  function pictureBox() {
    const m = building.meta;
    return { x: sx(m.ox), y: sy(m.oy + m.h * m.res), w: m.w * m.res * view.k,
             h: m.h * m.res * view.k };
  }

  function placeBox(p) {
    const off = offsetOf(p.id);
    const e = extents.get(p.id);
    if (!off || !e || e.x0 === undefined) return null;
    return { x: sx(off.x + e.x0), y: sy(off.y + e.y1),
             w: (e.x1 - e.x0) * view.k, h: (e.y1 - e.y0) * view.k };
  }

  // a place with no outline yet: the box around its name
  function fallbackBox(p) {
    const off = offsetOf(p.id);
    return off ? { x: sx(off.x) - 20, y: sy(off.y) - 26, w: 40, h: 28 } : null;
  }

  function placeMarks() {
    const marks = [];
    for (const p of model.places.values()) {
      const off = offsetOf(p.id);
      if (!off) continue;
      const lease = leaseOf("place", p.id, p.lease);
      const outline = placeBox(p);
      marks.push({ p, x: sx(off.x), y: sy(off.y), outline, box: outline || fallbackBox(p),
                   holder: lease ? lease.holder_name || agentName(lease.holder) : null });
    }
    return marks;
  }

  function drawPlaces(ctx, marks) {
    ctx.save();
    ctx.setLineDash([5, 3]);
    ctx.lineWidth = 1.2;
    ctx.strokeStyle = "#3a4a66";
    ctx.beginPath();
    let selected = null;
    for (const { p, outline: b } of marks) {
      if (!b) continue;
      if (selectedPlace === p.id) selected = b;
      ctx.rect(b.x, b.y, b.w, b.h);
    }
    ctx.stroke();
    if (selected) {
      ctx.setLineDash([]); ctx.lineWidth = 2.5; ctx.strokeStyle = "#1f5fd6";
      ctx.strokeRect(selected.x, selected.y, selected.w, selected.h);
    }
    ctx.restore();
    // the name where the place's frame begins (where its mapper started: inside the place)
    for (const { p, x, y, holder } of marks) {
      label(ctx, p.name, x, y - 14, "600 12px system-ui, sans-serif", "#23314d");
      if (holder) label(ctx, `◆ ${holder}`, x, y - 2, "11px system-ui, sans-serif", "#8a6500");
    }
  }

  // a reservation shows first (an agent is in the doorway now, trying it again perhaps);
  // then impassable: agents failed to cross it and nobody has linked it
  function gatewayState(g) {
    const res = leaseOf("gateway", g.id, g.reservation);
    if (res) return ["reserved", res.holder_name || agentName(res.holder)];
    if (g.impassable) return ["impassable", ""];
    return [g.place_b === null ? "unexplored" : "linked", ""];
  }

  // what a person reads of a gateway's failed crossings: the newest reason, who and when
  function failureText(g) {
    const f = g.failures || [];
    if (!f.length) return "";
    const who = f.map((x) => `${x.agent}${x.count > 1 ? ` ×${x.count}` : ""}`).join(", ");
    const more = g.failed_agents > f.length ? ` and ${g.failed_agents - f.length} more` : "";
    return `${f[0].reason} (${who}${more}; ${ago(f[0].at)})`;
  }

  function gatewayTitle(g) {
    const [st, holder] = gatewayState(g);
    const where = `${placeName(g.place_a)} – ${g.place_b === null ? "?" : placeName(g.place_b)}`;
    let text = `gateway ${g.id} (${where}): ${st}${holder ? " by " + holder : ""}`;
    const failed = failureText(g);
    if (failed) text += `\n${g.impassable ? "why" : "failed crossings"}: ${failed}`;
    return text;
  }

  function gatewayMarks() {
    const marks = [];
    for (const g of model.gateways.values()) {
      const off = offsetOf(g.place_a);
      if (!off) continue;
      const [st, holder] = gatewayState(g);
      // a mark at the doorway's centre, sized by its width but kept small: a wide opening
      // must not hide the robots that pass it
      marks.push({ g, st, holder, x: sx(off.x + g.x), y: sy(off.y + g.y),
                   r: Math.min(Math.max(g.width * view.k / 2, 5), 11) });
    }
    return marks;
  }

  function drawGateways(ctx, marks) {
    ctx.save();
    ctx.lineWidth = 2.5;
    for (const st of Object.keys(GATEWAY_COLOURS)) {
      const list = marks.filter((m) => m.st === st);
      if (!list.length) continue;
      ctx.setLineDash(st === "unexplored" ? [3, 2] : []);
      ctx.strokeStyle = GATEWAY_COLOURS[st];
      ctx.fillStyle = st === "reserved" ? "#c0152a55" : st === "impassable" ? "#ffffffdd"
        : "#ffffff88";
      ctx.beginPath();
      for (const { x, y, r } of list) { ctx.moveTo(x + r, y); ctx.arc(x, y, r, 0, 2 * Math.PI); }
      ctx.fill();
      ctx.stroke();
      if (st === "impassable") {  // a cross: no way through here
        ctx.beginPath();
        for (const { x, y, r } of list) {
          const d = r * 0.6;
          ctx.moveTo(x - d, y - d); ctx.lineTo(x + d, y + d);
          ctx.moveTo(x + d, y - d); ctx.lineTo(x - d, y + d);
        }
        ctx.stroke();
      }
    }
    ctx.restore();
    for (const { x, y, r, holder, st } of marks) {
      if (st === "reserved") {
        label(ctx, holder, x, y - r - 3, "10px system-ui, sans-serif", GATEWAY_COLOURS.reserved);
      }
    }
  }

  // the hooks of the building layer, at the current view
  function buildingHooks() {
    const picture = $("map-picture");
    if (building.meta && building.picture) {
      const b = pictureBox();
      placeHook(picture.hook || (picture.hook = { node: picture, box: "" }), b.x, b.y, b.w, b.h);
      setData(picture, "version", String(building.version));
      picture.hidden = false;
    }
    for (const { p, box: b, holder } of placeMarks()) {
      const h = hook(hooks.places, p.id, "place");
      placeHook(h, b.x, b.y, b.w, b.h);
      setData(h.node, "place", p.name);
      setData(h.node, "token", holder);
    }
    sweep(hooks.places);
    for (const { g, st, holder, x, y, r } of gatewayMarks()) {
      const h = hook(hooks.gateways, g.id, "gateway");
      placeHook(h, x - r, y - r, 2 * r, 2 * r);
      setData(h.node, "gateway", String(g.id));
      setData(h.node, "state", st);
      setData(h.node, "holder", holder || null);
      setData(h.node, "reason", g.impassable ? g.impassable_reason : null);
    }
    sweep(hooks.gateways);
  }

  // The robots' layer is the one drawn in every frame that has a change: one path per colour
  // for the trails, the bodies and the noses (a handful of fills and strokes, whatever the
  // number of robots). Their hooks follow at most every HOOK_MS (and once after the last
  // change): moving fifty elements in each frame cost more than drawing the robots.
  // A robot's body and nose, drawn once per colour and size into a small bitmap, then only
  // copied, turned to its heading: a software canvas rasterises a path over its whole bounds,
  // so fifty small shapes in one path cost far more than fifty small copies.
  const sprites = new Map();
  function robotSprite(colour, r) {
    const scale = dpr();
    const k = `${colour}|${r}|${scale}`;
    let sp = sprites.get(k);
    if (!sp) {
      if (sprites.size > 64) sprites.clear();
      const half = Math.ceil(r + 2);
      const c = document.createElement("canvas");
      c.width = c.height = Math.ceil(2 * half * scale);
      const g = c.getContext("2d");
      g.setTransform(scale, 0, 0, scale, half * scale, half * scale);
      g.lineWidth = 1.5; g.strokeStyle = "#fff"; g.fillStyle = colour;
      g.beginPath(); g.arc(0, 0, r, 0, 2 * Math.PI); g.fill(); g.stroke();
      // the nose points east in the bitmap: along the heading once turned
      g.fillStyle = "#fff";
      g.beginPath(); g.moveTo(r * 0.95, 0); g.lineTo(-r * 0.3, -r * 0.5); g.lineTo(-r * 0.3, r * 0.5);
      g.fill();
      sp = { c, half };
      sprites.set(k, sp);
    }
    return sp;
  }
  // a Pioneer is about 0.45 m across; in half pixels, so a zoom makes few sprite sizes
  const robotRadius = () => Math.round(Math.max(0.2 * view.k, 6) * 2) / 2;

  function shownRobots() {
    const shown = [];
    for (const a of model.agents.values()) {
      const p = agentPose(a);
      if (p) shown.push([a, p, sx(p.x), sy(p.y)]);
    }
    return shown;
  }

  function drawRobots(ctx) {
    const r = robotRadius();
    const shown = shownRobots();
    const byColour = new Map();
    for (const item of shown) {
      const c = STATE_COLOURS[item[0].state] || "#444";
      if (!byColour.has(c)) byColour.set(c, []);
      byColour.get(c).push(item);
    }
    ctx.save();
    ctx.lineJoin = "round";
    ctx.lineWidth = 2;
    ctx.globalAlpha = 0.55;
    for (const [c, list] of byColour) {
      ctx.strokeStyle = c;
      ctx.beginPath();
      for (const [a] of list) {
        const t = trails.get(a.id);
        if (!t || t.length < 2) continue;
        ctx.moveTo(sx(t[0][0]), sy(t[0][1]));
        for (let i = 1; i < t.length; i++) ctx.lineTo(sx(t[i][0]), sy(t[i][1]));
      }
      ctx.stroke();
    }
    ctx.restore();
    const scale = dpr();
    for (const [c, list] of byColour) {
      const { c: sprite, half } = robotSprite(c, r);
      for (const [, p, x, y] of list) {
        // the heading: counter-clockwise from east in the world, so -theta on a y-down screen
        const cos = Math.cos(-p.theta), sin = Math.sin(-p.theta);
        ctx.setTransform(scale * cos, scale * sin, -scale * sin, scale * cos, scale * x, scale * y);
        ctx.drawImage(sprite, -half, -half, 2 * half, 2 * half);
      }
    }
    ctx.setTransform(scale, 0, 0, scale, 0, 0);
    for (const [a, , x, y] of shown) {
      label(ctx, a.name, x, y - r - 4, "600 11px system-ui, sans-serif", "#111");
    }
    drawGoals(ctx, shown);
    hooksSoon();
  }

  const HOOK_MS = 200;
  let hooksAt = -Infinity;
  let hooksTimer = null;
  let hooksBuilt = "";  // the view and building the hooks were last placed for
  function hooksSoon() {
    if (hooksTimer !== null) return;
    const wait = hooksAt + HOOK_MS - performance.now();
    if (wait <= 0) { allHooks(); return; }
    hooksTimer = setTimeout(() => { hooksTimer = null; allHooks(); }, wait);
  }

  function allHooks() {
    hooksAt = performance.now();
    const built = `${view.k},${view.tx},${view.ty},${screen.w},${screen.h},${staticVersion}`;
    if (hooksBuilt !== built) { hooksBuilt = built; buildingHooks(); }
    robotHooks();
  }

  function robotHooks() {
    const r = robotRadius();
    for (const [a, p, x, y] of shownRobots()) {
      const h = hook(hooks.robots, a.id, "robot");
      placeHook(h, x - r, y - r, 2 * r, 2 * r);
      setData(h.node, "agent", a.name);
      setData(h.node, "state", a.state);
      setData(h.node, "x", p.x.toFixed(3));
      setData(h.node, "y", p.y.toFixed(3));
      setData(h.node, "theta", p.theta.toFixed(3));
      setData(h.node, "goal", goals.has(a.id) ? placeName(goals.get(a.id)) : null);
    }
    sweep(hooks.robots);
  }

  // a navigation goal: a dashed line from the robot to the place it was sent to, and a flag
  function drawGoals(ctx, shown) {
    if (!goals.size) return;
    ctx.save();
    ctx.setLineDash([6, 4]);
    ctx.lineWidth = 1.5;
    ctx.strokeStyle = "#1f5fd6";
    ctx.fillStyle = "#1f5fd6";
    for (const [a, , x, y] of shown) {
      const off = offsetOf(goals.get(a.id));
      if (!off) continue;
      const gx = sx(off.x), gy = sy(off.y);
      ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(gx, gy); ctx.stroke();
      ctx.beginPath(); ctx.moveTo(gx, gy); ctx.lineTo(gx, gy - 16); ctx.lineTo(gx + 10, gy - 12);
      ctx.lineTo(gx, gy - 8); ctx.fill();
    }
    ctx.restore();
  }

  function gatewayAt(px, py) {
    let best = null;
    for (const { g, x, y, r } of gatewayMarks()) {
      const d = Math.hypot(px - x, py - y);
      if (d <= r + 3 && (!best || d < best.d)) best = { g, d };
    }
    return best && best.g;
  }

  function placeAt(px, py) {
    let best = null;
    for (const p of model.places.values()) {
      const b = placeBox(p) || fallbackBox(p);
      if (b && px >= b.x && px <= b.x + b.w && py >= b.y && py <= b.y + b.h &&
          (!best || b.w * b.h < best.area)) best = { id: p.id, area: b.w * b.h };
    }
    return best && best.id;
  }

  // ---- panels --------------------------------------------------------------------------
  let panelsQueued = false;
  function schedulePanels() {
    if (panelsQueued) return;
    panelsQueued = true;
    setTimeout(() => { panelsQueued = false; renderPanels(); }, 100);
  }

  const ago = (t) => {
    if (!t) return "never";
    const s = Math.max(0, Math.round((Date.now() - Date.parse(t)) / 1000));
    return s < 120 ? `${s} s ago` : `${Math.round(s / 60)} min ago`;
  };
  const rows = { agents: new Map(), places: new Map(), gateways: new Map() };
  const setText = (node, text) => { if (node.textContent !== text) node.textContent = text; };
  const setClass = (node, cls) => { if (node.className !== cls) node.className = cls; };

  function agentRow(a) {
    let r = rows.agents.get(a.id);
    if (r) return r;
    const info = el("tr", { "data-agent-row": a.name });
    const cells = {};
    for (const k of ["name", "state", "mode", "place", "battery", "faults", "seen", "link"]) {
      cells[k] = el("td", { "data-field": k });
      info.appendChild(cells[k]);
    }
    const ctl = el("tr", { "data-agent-controls": a.name });
    const td = el("td", { colspan: "8", class: "controls" });
    const result = el("span", { class: "result", role: "status" });
    for (const c of ["pause", "resume", "halt"]) {
      const b = el("button", { type: "button", "data-command": c }, c);
      if (c === "halt") b.className = "danger";
      b.onclick = () => command(a.id, c, result);
      td.appendChild(b);
    }
    const mode = el("select", { "aria-label": "order" });
    for (const m of ["explore", "navigate", "refine"]) mode.appendChild(el("option", { value: m }, m));
    const goal = el("select", { "aria-label": "goal place" });
    const go = el("button", { type: "button", "data-order": "" }, "order");
    go.onclick = () => order(a.id, mode.value, goal.value, result);
    const pick = el("button", { type: "button", "data-pick-goal": "",
                                title: "click a place on the map to send the robot there" },
                    "goal on map");
    pick.onclick = () => startPicking(a.id, result);
    td.append(" ", mode, goal, go, " ", pick, result);
    ctl.appendChild(td);
    $("agents").append(info, ctl);
    r = { info, ctl, cells, goal, goalsKey: "" };
    rows.agents.set(a.id, r);
    return r;
  }

  function renderPanels() {
    const agents = [...model.agents.values()].sort((p, q) => p.id - q.id);
    const goalsKey = [...model.places.values()].map((p) => `${p.id}:${p.name}`).join(",");
    for (const a of agents) {
      const r = agentRow(a);
      const c = r.cells;
      setText(c.name, a.name);
      setText(c.state, a.state);
      setClass(c.state, `state-${a.state}`);
      setText(c.mode, a.mode);
      setText(c.place, placeName(a.place_id));
      setText(c.battery, a.battery === null || a.battery === undefined ? "-"
        : `${Math.round(a.battery)} %`);
      const f = fault(a);
      setText(c.faults, f || "none");
      setClass(c.faults, f ? "fault" : "");
      setText(c.seen, ago(a.last_seen));
      setText(c.link, model.connected.has(a.id) ? "session" : a.state === "lost" ? "none" : "http");
      if (r.goalsKey !== goalsKey) {
        r.goalsKey = goalsKey;
        const keep = r.goal.value;
        r.goal.replaceChildren(el("option", { value: "" }, "(no goal)"));
        for (const p of model.places.values()) r.goal.appendChild(el("option", { value: p.id }, p.name));
        r.goal.value = keep;
      }
    }
    for (const [id, r] of rows.agents) {
      if (!model.agents.has(id)) { r.info.remove(); r.ctl.remove(); rows.agents.delete(id); }
    }
    for (const p of [...model.places.values()].sort((x, y) => x.id - y.id)) {
      let r = rows.places.get(p.id);
      if (!r) {
        const tr = el("tr", { class: "place-row", "data-place-row": p.name });
        const cells = {};
        for (const k of ["name", "versions", "token", "flags"]) {
          cells[k] = el("td", { "data-field": k }); tr.appendChild(cells[k]);
        }
        tr.onclick = () => showPlace(p.id);
        $("places").appendChild(tr);
        r = { tr, cells };
        rows.places.set(p.id, r);
      }
      const lease = leaseOf("place", p.id, p.lease);
      setText(r.cells.name, p.name);
      if (r.tr.dataset.placeRow !== p.name) r.tr.dataset.placeRow = p.name;
      setText(r.cells.versions, String(p.latest_version || "-"));
      setText(r.cells.token, lease ? lease.holder_name || agentName(lease.holder) : "-");
      setText(r.cells.flags, (p.flags || []).join(", "));
      r.tr.classList.toggle("selected", selectedPlace === p.id);
    }
    renderGateways();
  }

  // one row per gateway, the impassable ones first; a "clear" button where agents failed
  let gatewaysOrder = "";
  let selectedGateway = null;
  function gatewayRow(g) {
    let r = rows.gateways.get(g.id);
    if (r) return r;
    const tr = el("tr", { "data-gateway-row": String(g.id) });
    const cells = {};
    for (const k of ["id", "between", "state", "detail", "control"]) {
      cells[k] = el("td", { "data-field": k }); tr.appendChild(cells[k]);
    }
    const clear = el("button", { type: "button", "data-clear-failures": String(g.id),
                                 title: "forget the failed crossings: the fleet tries again" },
                     "clear");
    const result = el("span", { class: "result", role: "status" });
    clear.onclick = () => clearFailures(g.id, result);
    cells.control.append(clear, result);
    tr.onclick = (e) => { if (e.target !== clear) selectGateway(g.id); };
    r = { tr, cells, clear };
    rows.gateways.set(g.id, r);
    return r;
  }

  // redone when the building changes (a gateway, a lease, a place), and once a second for
  // the "… s ago": not for every robot's move (the page shows hundreds of gateways)
  let gatewaysDrawn = -1;
  let gatewaysAt = -Infinity;
  function renderGateways(force = false) {
    const now = performance.now();
    if (!force && gatewaysDrawn === staticVersion && now - gatewaysAt < 1000) return;
    gatewaysDrawn = staticVersion;
    gatewaysAt = now;
    const list = [...model.gateways.values()].sort((p, q) =>
      (q.impassable ? 1 : 0) - (p.impassable ? 1 : 0) || p.id - q.id);
    for (const g of list) {
      const r = gatewayRow(g);
      const [st, holder] = gatewayState(g);
      setText(r.cells.id, String(g.id));
      setText(r.cells.between, `${placeName(g.place_a)} – ` +
        (g.place_b === null ? "?" : placeName(g.place_b)));
      setText(r.cells.state, st);
      setClass(r.cells.state, `gw-state ${st}`);
      const failed = failureText(g);
      setText(r.cells.detail, holder ? `reserved by ${holder}` + (failed ? `; failed: ${failed}` : "")
        : failed || "");
      setClass(r.cells.detail, g.impassable ? "fault" : "");
      r.clear.hidden = !(g.failures && g.failures.length);
      r.tr.classList.toggle("selected", selectedGateway === g.id);
      setData(r.tr, "state", st);
    }
    const order = list.map((g) => g.id).join(",");
    if (order !== gatewaysOrder) {
      gatewaysOrder = order;
      $("gateways").replaceChildren(...list.map((g) => rows.gateways.get(g.id).tr));
    }
    for (const [id, r] of rows.gateways) {
      if (!model.gateways.has(id)) { r.tr.remove(); rows.gateways.delete(id); }
    }
    $("gateways-count").textContent = model.gateways.size
      ? `${list.filter((g) => g.impassable).length} impassable of ${model.gateways.size}` : "";
  }

  function selectGateway(gid) {
    selectedGateway = gid;
    renderGateways(true);
    const r = rows.gateways.get(gid);
    if (r) r.tr.scrollIntoView({ block: "nearest" });
  }

  async function clearFailures(gid, resultNode) {
    showResult(resultNode, true, "clear …");
    try {
      const g = await api("DELETE", `/gateways/${gid}/failures`);
      model.gateways.set(g.id, g);  // the event follows; show the answer at once
      showResult(resultNode, true, "cleared");
      staticChanged(); scheduleDraw(); schedulePanels();
    } catch (err) {
      showResult(resultNode, false, `clear failed: ${err.message}`);
    }
  }

  let selectedPlace = null;
  async function showPlace(pid) {
    selectedPlace = pid;
    staticChanged();
    const box = $("place-detail");
    box.hidden = false;
    const p = model.places.get(pid);
    scheduleDraw(); schedulePanels();
    let versions = [];
    try { versions = p && p.latest_version ? await api("GET", `/places/${pid}/maps`) : []; }
    catch (err) { box.replaceChildren(el("p", { class: "error" }, err.message)); return; }
    const list = el("table");
    list.appendChild(el("tr")).append(el("th", {}, "version"), el("th", {}, "when"),
                                      el("th", {}, "author"), el("th", {}, ""));
    const picture = el("div", { class: "version-view" });
    for (const v of versions.slice().reverse()) {
      const tr = el("tr", { "data-version-row": String(v.version) });
      const b = el("button", { type: "button", "data-show-version": String(v.version) }, "show");
      b.onclick = () => showVersion(pid, v.version, picture);
      tr.append(el("td", {}, String(v.version)),
                el("td", {}, new Date(v.created_at).toLocaleString()),
                el("td", {}, v.author || "-"), el("td", {}));
      tr.lastChild.appendChild(b);
      list.appendChild(tr);
    }
    box.replaceChildren(el("h2", {}, `${p ? p.name : pid}: ${versions.length} versions`),
                        renameForm(pid, p ? p.name : ""),
                        versions.length ? list : el("p", {}, "no map yet"));
    if (versions.length > 1) box.appendChild(diffForm(pid, versions, picture));
    box.appendChild(picture);
    if (versions.length) showVersion(pid, versions[versions.length - 1].version, picture);
  }

  function renameForm(pid, name) {
    const form = el("form", { "data-rename": "", autocomplete: "off" });
    const input = el("input", { name: "name", value: name, size: "18", maxlength: "100",
                                "aria-label": "new name", spellcheck: "false" });
    const result = el("span", { class: "result", role: "status" });
    form.append(input, el("button", { type: "submit" }, "rename"), result);
    form.onsubmit = async (e) => {
      e.preventDefault();
      const before = placeName(pid);
      showResult(result, true, "rename …");
      try {
        const res = await api("PATCH", `/places/${pid}`, { name: input.value.trim() });
        showResult(result, true, `renamed to ${res.name}`);
        log(`place ${before} renamed to ${res.name}`);
      } catch (err) {
        showResult(result, false, `rename failed: ${err.message}`);
      }
    };
    return form;
  }

  function diffForm(pid, versions, into) {
    const form = el("form", { "data-diff-form": "" });
    const pickV = (label, chosen) => {
      const sel = el("select", { "aria-label": label });
      for (const v of versions) sel.appendChild(el("option", { value: v.version }, `v${v.version}`));
      sel.value = String(chosen);
      return sel;
    };
    const n = versions.length;
    const from = pickV("from version", versions[n - 2].version);
    const to = pickV("to version", versions[n - 1].version);
    form.append("compare ", from, " with ", to, " ",
                el("button", { type: "submit", "data-diff": "" }, "difference"));
    form.onsubmit = (e) => {
      e.preventDefault();
      showDiff(pid, Number(from.value), Number(to.value), into);
    };
    return form;
  }

  async function showVersion(pid, version, into) {
    try {
      const m = await api("GET", `/places/${pid}/maps/${version}`);
      const canvas = gridCanvas(m.data, m.width, m.height);
      canvas.style.width = `${Math.min(m.width * 3, 440)}px`;
      into.replaceChildren(el("p", {}, `version ${version} by ${m.author || "-"}`), canvas);
      into.dataset.shows = `v${version}`;
    } catch (err) {
      into.replaceChildren(el("p", { class: "error" }, err.message));
    }
  }

  // ---- the difference between two versions of a place's map ----------------------------
  // Each cell of the union of both grids (the place's frame; a cell outside a grid is
  // unknown there) falls in one class; unchanged cells are drawn faded, changed ones in colour.
  const DIFF_CLASSES = {
    same: null,
    "newly-free": [46, 160, 67],   // unknown before, free now: explored
    "newly-wall": [120, 40, 160],  // unknown before, a wall now
    "now-free": [31, 119, 180],    // a wall before, free now (a door opened, a wrong wall)
    "now-wall": [214, 39, 40],     // free before, a wall now (something put there)
    forgotten: [230, 120, 0],      // known before, unknown now
  };
  const cellKind = (v) => (v === 0 ? 0 : v === 100 ? 1 : 2);  // free, wall, unknown (byte 255)
  const diffClass = (a, b) => {
    if (a === b) return "same";
    if (b === 2) return "forgotten";
    if (a === 2) return b === 0 ? "newly-free" : "newly-wall";
    return b === 0 ? "now-free" : "now-wall";
  };

  function diffGrids(a, b) {
    if (Math.abs(a.resolution - b.resolution) > 1e-9) {
      throw new Error(`the versions have different resolutions (${a.resolution} m, ` +
                      `${b.resolution} m)`);
    }
    const res = a.resolution;
    const cellOf = (g) => [Math.round(g.origin[0] / res), Math.round(g.origin[1] / res)];
    const [ac, ar] = cellOf(a), [bc, br] = cellOf(b);
    const c0 = Math.min(ac, bc), r0 = Math.min(ar, br);
    const w = Math.max(ac + a.width, bc + b.width) - c0;
    const h = Math.max(ar + a.height, br + b.height) - r0;
    const rawA = atob(a.data), rawB = atob(b.data);
    const at = (g, raw, gc, gr, c, r) => {
      const i = c - (gc - c0), j = r - (gr - r0);
      return i < 0 || j < 0 || i >= g.width || j >= g.height ? 2
        : cellKind(raw.charCodeAt(j * g.width + i));
    };
    const canvas = document.createElement("canvas");
    canvas.width = w; canvas.height = h;
    const ctx = canvas.getContext("2d");
    const img = ctx.createImageData(w, h);
    const px = img.data;
    const counts = Object.fromEntries(Object.keys(DIFF_CLASSES).map((k) => [k, 0]));
    const faded = [250, 232, 214];  // free, wall, unknown as they were in both
    for (let r = 0; r < h; r++) {
      for (let c = 0; c < w; c++) {
        const va = at(a, rawA, ac, ar, c, r), vb = at(b, rawB, bc, br, c, r);
        const k = diffClass(va, vb);
        counts[k] += 1;
        const rgb = DIFF_CLASSES[k] || [faded[vb], faded[vb], faded[vb]];
        const i = ((h - 1 - r) * w + c) * 4;  // north up
        px[i] = rgb[0]; px[i + 1] = rgb[1]; px[i + 2] = rgb[2]; px[i + 3] = 255;
      }
    }
    ctx.putImageData(img, 0, 0);
    return { canvas, counts };
  }

  async function showDiff(pid, va, vb, into) {
    into.dataset.shows = `v${va}-v${vb}`;
    try {
      if (va === vb) throw new Error("pick two different versions");
      const [a, b] = await Promise.all([api("GET", `/places/${pid}/maps/${va}`),
                                        api("GET", `/places/${pid}/maps/${vb}`)]);
      const { canvas, counts } = diffGrids(a, b);
      canvas.style.width = `${Math.min(canvas.width * 3, 440)}px`;
      const legend = el("p", { class: "diff-legend" });
      for (const [k, rgb] of Object.entries(DIFF_CLASSES)) {
        if (!rgb) continue;
        const sw = el("span", { class: "sw" });
        sw.style.background = `rgb(${rgb.join(",")})`;
        legend.append(sw, `${k.replace("-", " ")} ${counts[k]} `);
      }
      const changed = Object.entries(counts).filter(([k]) => k !== "same")
        .reduce((n, [, v]) => n + v, 0);
      const head = el("p", { "data-diff-result": `v${va}-v${vb}` },
                      `v${va} → v${vb} (${a.author || "-"} → ${b.author || "-"}): ` +
                      `${changed} cells changed of ${canvas.width * canvas.height}`);
      for (const [k, v] of Object.entries(counts)) head.dataset[k.replace(/-(\w)/, (_, c) => c.toUpperCase())] = String(v);
      into.replaceChildren(head, legend, canvas);
    } catch (err) {
      into.replaceChildren(el("p", { class: "error" }, `difference failed: ${err.message}`));
    }
  }

  // ---- a navigation goal picked on the map ---------------------------------------------
  let picking = null;  // {agentId, result} while the operator picks a goal place
  function startPicking(agentId, result) {
    picking = { agentId, result };
    document.body.dataset.picking = agentName(agentId);
    $("pick-banner").textContent =
      `Click the place ${agentName(agentId)} should go to (Esc cancels)`;
    $("pick-banner").hidden = false;
    showResult(result, true, "pick a place on the map");
  }

  function stopPicking() {
    picking = null;
    delete document.body.dataset.picking;
    $("pick-banner").hidden = true;
  }

  function pickGoal(pid) {
    const { agentId, result } = picking;
    if (pid === null) { showResult(result, false, "no place there: click inside a place"); return; }
    stopPicking();
    order(agentId, "navigate", pid, result);
  }

  function log(text, isError = false) {
    const li = el("li", isError ? { class: "error" } : {});
    li.append(el("time", {}, new Date().toLocaleTimeString()), text);
    const ol = $("log");
    ol.prepend(li);
    while (ol.childElementCount > LOG_LINES) ol.lastElementChild.remove();
  }

  // ---- start ---------------------------------------------------------------------------
  $("key").value = key;
  $("login").addEventListener("submit", (e) => {
    e.preventDefault();
    key = $("key").value.trim();
    sessionStorage.setItem("pikeOperatorKey", key);
    connect();
  });
  for (const b of document.querySelectorAll("[data-all]")) {
    b.addEventListener("click", () => command(null, b.dataset.all, $("all-result")));
  }
  installPanZoom();
  document.addEventListener("keydown", (e) => {
    if (e.key === "Escape" && picking) {
      showResult(picking.result, true, "goal not picked");
      stopPicking();
    }
  });
  setInterval(schedulePanels, 1000);  // keep "seen" fresh
  // for tools and benchmarks: counters, and the event path the socket uses
  // settled(): the building layer is drawn sharp at the current view, no frame is due, and
  // the hooks stand where that view puts them (they follow at most every HOOK_MS)
  const settled = () => !drawQueued && moving.timer === null && layer.k === view.k &&
    layer.tx === view.tx && layer.ty === view.ty &&
    layer.content === `${screen.w},${screen.h},${staticVersion}` && hooksTimer === null &&
    hooksBuilt === `${view.k},${view.tx},${view.ty},${screen.w},${screen.h},${staticVersion}`;
  window.pikeDashboard = { stats, view, fit, draw, apply, model, extents, settled };
  connect();
})();
