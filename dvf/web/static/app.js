// dvf watch --web: the page. One EventSource; a snapshot, then deltas merged into `state`; drawn at most once a
// frame. No library: the drawing and the chart are plain SVG.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
// A city's voltage shortfall, in bins (V): [upper bound, label, colour].
const SHORT = [[0, "none", "#c8e6c9"], [1, "< 1 V", "#fff59d"], [5, "1–5 V", "#ffcc80"],
               [20, "5–20 V", "#ff7043"], [Infinity, "≥ 20 V", "#b71c1c"]];
const UNSEEN = "#e0e0e0";  // a city with no voltage seen yet
const STATUS = ["up", "holding", "away"];  // a distributor's membership
const LABEL_MIN_PX = 10;  // a symbol smaller than this (radius on screen) keeps its label for the tooltip
const MAX_PX_PER_UNIT = 110;  // a small grid is not blown up past this (px per unit of the grid's positions)
const LABEL_MAX_PX = 15;  // font size of a label on screen, at most
const EVENTS_SHOWN = 300;
const REQUEST = {"-1": "halve", "0": "same", "1": "double"};

let state = null;        // the last snapshot with every delta since merged in
let skew = 0;            // the server's clock minus this page's, ms
let box = null;          // the drawing's full extent [x, y, w, h]; `view` is what is shown (zoom, pan)
let view = null;
let home = null;         // the view that reset() gives
let at = null;           // the replay position (a chart bucket), or null: the latest
let hovered = null;      // {kind, id} under the pointer
let playing = null;      // the replay's timer
let pending = false;
const $ = (id) => document.getElementById(id);

// ---- the stream --------------------------------------------------------------------------------------------
function connect() {
  const es = new EventSource("/events");
  es.onopen = () => setText($("conn"), "connected to the watcher");
  es.onerror = () => setText($("conn"), "watcher unreachable: retrying…");
  es.onmessage = (e) => receive(JSON.parse(e.data));
}

function receive(msg) {
  skew = msg.now * 1000 - Date.now();
  if (msg.kind === "snapshot") {
    const fresh = !state || JSON.stringify(state.scene) !== JSON.stringify(msg.scene);
    state = msg;
    if (fresh) build();
  } else if (state) {
    for (const sec of ["run", "nodes", "lines", "cities", "procs", "avg", "chart"]) {
      if (msg[sec]) Object.assign(state[sec], msg[sec]);
    }
    const last = state.events.length ? state.events[state.events.length - 1].seq : 0;
    for (const e of msg.events || []) if (e.seq > last) state.events.push(e);
    if (state.events.length > 5000) state.events.splice(0, state.events.length - 5000);
  }
  redraw();
}

function redraw() {
  if (pending) return;
  pending = true;
  requestAnimationFrame(() => { pending = false; draw(); });
}

// ---- small helpers -----------------------------------------------------------------------------------------
function make(tag, attrs = {}, parent = null, ns = SVG) {
  const e = ns ? document.createElementNS(ns, tag) : document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}
function setText(e, text) { if (e.textContent !== text) e.textContent = text; }
function fmt(x, digits = 4) {
  if (x === null || x === undefined) return "–";
  const a = Math.abs(x);
  if (a !== 0 && (a >= 1e6 || a < 1e-3)) return Number(x).toExponential(2);
  let s = Number(x).toPrecision(digits);
  if (s.includes("e")) s = String(Number(s));  // toPrecision(1) of 100 is "1e+2"
  return s.includes(".") ? s.replace(/\.?0+$/, "") : s;
}
function count(n) { return n === null || n === undefined ? "–" : Number(n).toLocaleString("en-US"); }
function ticks(n) { return n >= 10000 ? `${Math.round(n / 1000)}k` : n >= 1000 ? `${(n / 1000).toFixed(1)}k` : `${n}`; }
function duration(s) {
  if (s === null || s === undefined) return "–";
  s = Math.round(s);
  const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), r = s % 60;
  return h ? `${h} h ${m} min` : m ? `${m} min ${r} s` : `${r} s`;
}
function age(last) { return last === null || last === undefined ? null : Math.max(0, (Date.now() + skew) / 1000 - last); }
function shortBin(short) { return SHORT.find(([hi]) => short <= hi); }
function sceneNode(id) { return state.scene.nodes.find((n) => n.id === id); }
function nBuckets() { return Math.ceil(state.run.total / state.run.bucket); }
function replaying() { return state.run.status === "replay" || state.run.status === "ended"; }

// ---- the drawing -------------------------------------------------------------------------------------------
function build() {
  const sc = state.scene, svg = $("grid");
  svg.replaceChildren();
  setText($("title"), `dvf watch · run ${sc.run}`);
  setText($("grid-title"), sc.title);
  document.title = `dvf watch · ${sc.run}`;
  const xs = sc.nodes.map((n) => n.x), ys = sc.nodes.map((n) => -n.y), pad = 2.5 * sc.r;
  box = [Math.min(...xs) - pad, Math.min(...ys) - pad, Math.max(...xs) - Math.min(...xs) + 2 * pad,
         Math.max(...ys) - Math.min(...ys) + 2 * pad];
  const where = Object.fromEntries(sc.nodes.map((n) => [n.id, [n.x, -n.y]]));
  const lines = make("g", {id: "lines"}, svg), hits = make("g", {}, svg), nodes = make("g", {id: "nodes"}, svg);
  const labels = make("g", {id: "labels"}, svg);
  for (const ln of sc.lines) {
    const [x1, y1] = where[ln.a], [x2, y2] = where[ln.b], ends = {x1, y1, x2, y2};
    make("line", {...ends, class: "line unknown", id: `line-${ln.id}`, "vector-effect": "non-scaling-stroke"}, lines);
    const hit = make("line", {...ends, class: "hit", "vector-effect": "non-scaling-stroke"}, hits);
    hover(hit, "line", ln.id);
  }
  const r = sc.r;
  for (const n of sc.nodes) {
    const [x, y] = where[n.id];
    let e;
    if (n.kind === "D") e = make("circle", {cx: x, cy: y, r}, nodes);
    else if (n.kind === "C") e = make("rect", {x: x - 0.85 * r, y: y - 0.85 * r, width: 1.7 * r, height: 1.7 * r}, nodes);
    else e = make("polygon", {points: `${x},${y - 1.1 * r} ${x - r},${y + 0.75 * r} ${x + r},${y + 0.75 * r}`}, nodes);
    e.setAttribute("class", `node ${n.kind}`);
    e.setAttribute("id", `node-${n.id}`);
    e.setAttribute("data-id", n.id);
    e.setAttribute("vector-effect", "non-scaling-stroke");
    hover(e, "node", n.id);
    const t = make("text", {x, y: y + (n.kind === "P" ? 0.2 * r : 0), class: `label ${n.kind}`, id: `label-${n.id}`},
                   labels);
    t.textContent = n.id;
  }
  zoomable(svg);
  legend();
  reset();
}

function reset() {
  // The whole grid, centred; a small one no bigger than MAX_PX_PER_UNIT; the drawing as high as it needs.
  const svg = $("grid");
  svg.style.height = `${Math.round(Math.max(280, Math.min(0.75 * window.innerHeight, svg.clientWidth * box[3] / box[2])))}px`;
  const w = Math.max(box[2], svg.clientWidth / MAX_PX_PER_UNIT);
  const h = Math.max(box[3], svg.clientHeight / MAX_PX_PER_UNIT);
  view = [box[0] - (w - box[2]) / 2, box[1] - (h - box[3]) / 2, w, h];
  home = view.slice();
  setView();
}

function setView() {
  const svg = $("grid");
  svg.setAttribute("viewBox", view.join(" "));
  // A label shows only where its symbol is big enough on screen to hold it: never over another symbol or label.
  const scale = Math.min(svg.clientWidth / view[2], svg.clientHeight / view[3]), r = state.scene.r;
  const big = r * scale >= LABEL_MIN_PX;
  for (const t of $("labels").children) {
    t.style.display = big ? "" : "none";
    if (!big) continue;
    // As big as LABEL_MAX_PX allows, then shrunk to its symbol's width as the browser measures the text.
    const kind = t.classList.contains("P") ? "P" : t.classList.contains("C") ? "C" : "D";
    const [high, wide] = {D: [0.9, 1.6], C: [0.9, 1.45], P: [0.6, 1.1]}[kind];
    const size = Math.min(high * r, LABEL_MAX_PX / scale);
    t.setAttribute("font-size", size);
    const w = t.getComputedTextLength();
    if (w > wide * r) t.setAttribute("font-size", size * wide * r / w);
  }
}

function zoomable(svg) {
  svg.addEventListener("wheel", (e) => {
    e.preventDefault();
    const k = Math.exp(Math.sign(e.deltaY) * 0.15), rect = svg.getBoundingClientRect();
    const fx = (e.clientX - rect.left) / rect.width, fy = (e.clientY - rect.top) / rect.height;
    // From a few symbols across to a little more than the whole grid.
    const k2 = Math.min(Math.max(k, 4 * state.scene.r / view[2]), 1.5 * Math.min(home[2] / view[2], home[3] / view[3]));
    const w = view[2] * k2, h = view[3] * k2;
    view = [view[0] + (view[2] - w) * fx, view[1] + (view[3] - h) * fy, w, h];
    setView();
  }, {passive: false});
  let drag = null;
  svg.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY, view[0], view[1]]; svg.classList.add("dragging"); });
  window.addEventListener("pointerup", () => { drag = null; svg.classList.remove("dragging"); });
  svg.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const rect = svg.getBoundingClientRect(), s = Math.max(view[2] / rect.width, view[3] / rect.height);
    view = [drag[2] - (e.clientX - drag[0]) * s, drag[3] - (e.clientY - drag[1]) * s, view[2], view[3]];
    setView();
  });
  svg.addEventListener("dblclick", reset);
  window.addEventListener("resize", reset);
}

function legend() {
  const lg = $("legend"), n = state.scene.n_levels;
  lg.replaceChildren();
  const group = (title) => { const g = make("span", {class: "group"}, lg, null); make("b", {}, g, null).textContent = title; return g; };
  const item = (g, text, draw) => {
    const it = make("span", {class: "item"}, g, null), s = make("svg", {viewBox: "0 0 22 14"}, it);
    draw(s);
    make("span", {}, it, null).textContent = text;
  };
  const d = group("distributors");
  for (const s of STATUS) item(d, s, (v) => make("circle", {cx: 11, cy: 7, r: 5.5, class: `node D ${s}`}, v));
  const c = group("cities, voltage short");
  for (const [, text, colour] of SHORT) item(c, text, (v) => make("rect", {x: 5, y: 1.5, width: 11, height: 11, fill: colour, class: "node C"}, v));
  item(c, "not seen", (v) => make("rect", {x: 5, y: 1.5, width: 11, height: 11, fill: UNSEEN, class: "node C"}, v));
  const l = group("lines, resistor level");
  for (const lv of [0, Math.floor((n - 1) / 2), n - 1]) {
    item(l, `${lv}${lv === 0 ? " (r0)" : ` (${2 ** lv} r0)`}`, (v) => make("line", {x1: 1, y1: 7, x2: 21, y2: 7, ...lineStyle(lv)}, v));
  }
  item(l, "not seen", (v) => make("line", {x1: 1, y1: 7, x2: 21, y2: 7, class: "line unknown", "stroke-width": 2}, v));
  item(group("provider"), "", (v) => make("polygon", {points: "11,1 4,13 18,13", class: "node P"}, v));
}

function lineStyle(level) {
  // Low resistance (level 0) draws thick and dark, the highest level thin and pale.
  const f = level / Math.max(1, state.scene.n_levels - 1);
  const mix = (a, b) => Math.round(a + (b - a) * f);
  return {stroke: `rgb(${mix(26, 159)},${mix(35, 168)},${mix(126, 218)})`, "stroke-width": (5 - 4 * f).toFixed(2)};
}

// What the drawing shows at the replay position (membership from the events, holding from the chart), or now.
function nodeStatus(id) {
  if (at === null || at >= nBuckets() - 1) return state.nodes[id] ? state.nodes[id].s : "away";
  const tick = bucketEnd(at);
  let live = false;
  for (const e of state.events) {
    if (e.who === `node/${id}` && e.tick !== null && e.tick <= tick && (e.kind === "join" || e.kind === "leave")) live = e.kind === "join";
  }
  const b = state.chart[String(at)];
  return !live ? "away" : b && b[2].includes(id) ? "holding" : "up";
}
function bucketEnd(b) { return Math.min(state.run.total - 1, (b + 1) * state.run.bucket - 1); }
function latest() { return at === null || at >= nBuckets() - 1; }  // the values of now apply (not mid-replay)

function drawGrid() {
  const sc = state.scene, open = new Set(state.run.open || []), now = latest();
  $("grid-note").hidden = !(state.run.status === "replay" || (replaying() && !now));
  for (const ln of sc.lines) {
    const e = $(`line-${ln.id}`), lv = now ? state.lines[String(ln.id)] : undefined;
    if (open.has(ln.id) && now) { e.setAttribute("class", "line open"); e.removeAttribute("stroke"); continue; }
    if (lv === undefined) { e.setAttribute("class", "line unknown"); e.removeAttribute("stroke"); e.setAttribute("stroke-width", 2); continue; }
    const st = lineStyle(lv);
    e.setAttribute("class", "line");
    e.setAttribute("stroke", st.stroke);
    e.setAttribute("stroke-width", st["stroke-width"]);
  }
  for (const n of sc.nodes) {
    const e = $(`node-${n.id}`);
    if (n.kind === "D") {
      const s = nodeStatus(n.id);
      e.setAttribute("class", `node D ${s}${hovered && hovered.id === n.id ? " hover" : ""}`);
      e.setAttribute("data-status", s);
      $(`label-${n.id}`).setAttribute("class", `label D ${s}`);
    } else if (n.kind === "C") {
      const v = now ? state.cities[n.id] : undefined;
      e.setAttribute("fill", v === undefined || v === null ? UNSEEN : shortBin(Math.max(0, n.v_des - v))[2]);
      e.setAttribute("data-short", v === undefined || v === null ? "" : Math.max(0, n.v_des - v).toFixed(3));
    }
  }
}

// ---- the tooltip -------------------------------------------------------------------------------------------
function hover(e, kind, id) {
  e.addEventListener("pointerenter", (ev) => { hovered = {kind, id}; tip(ev); });
  e.addEventListener("pointermove", (ev) => tip(ev));
  e.addEventListener("pointerleave", () => { hovered = null; $("tip").hidden = true; redraw(); });
}

function tip(ev) {
  const t = $("tip");
  t.hidden = false;
  tipText();
  const x = Math.min(ev.clientX + 14, window.innerWidth - t.offsetWidth - 6);
  const y = Math.min(ev.clientY + 14, window.innerHeight - t.offsetHeight - 6);
  t.style.left = `${x}px`;
  t.style.top = `${y}px`;
}

function tipLines() {
  const {kind, id} = hovered;
  if (kind === "line") {
    const ln = state.scene.lines.find((l) => l.id === id), lv = state.lines[String(id)];
    return [`line ${id}: ${ln.a} – ${ln.b}`, latest() && lv !== undefined ? `resistor level ${lv} of 0–${state.scene.n_levels - 1} (${2 ** lv} r0)` : "level not seen"];
  }
  const n = sceneNode(id);
  if (n.kind === "P") return [`${id}: provider`, `${fmt(n.volt)} V`];
  if (n.kind === "C") {
    const v = latest() ? state.cities[id] : undefined;
    return [`${id}: city`, `wants ${fmt(n.v_des)} V`,
            v === undefined || v === null ? "voltage not seen (its distributor's observation carries it)" :
              `gets ${fmt(v, 5)} V, short ${fmt(Math.max(0, n.v_des - v), 3)} V`];
  }
  const st = state.nodes[id] || {}, s = nodeStatus(id), a = age(st.last);
  const out = [`${id}: distributor, ${s}`, `last message: ${a === null ? "none seen" : `${a.toFixed(1)} s ago`}`];
  if (latest() && st.vt !== undefined && st.vt !== null) {
    out.push(`V_i = ${fmt(st.v, 5)}  (tick ${st.vt})`, `reward R_i = ${fmt(st.r, 5)}`);
  } else {
    out.push("V_i, reward: none seen (they are on the wire only while the run goes)");
  }
  if (latest() && st.a) out.push(`action: ${st.a.map((r, k) => `line ${n.lines[k]} ${REQUEST[r]}`).join(", ")}  (tick ${st.at})`);
  else out.push("action: none seen");
  if (latest() && st.vo !== undefined && st.vo !== null) out.push(`own voltage ${fmt(st.vo, 5)} V`);
  out.push(`Q table ${count(n.states)} states × ${n.actions} actions = ${count(n.states * n.actions)} entries`);
  return out;
}

function tipText() {
  if (!hovered || !state) return;
  const t = $("tip"), lines = tipLines();
  t.replaceChildren();
  make("b", {}, t, null).textContent = lines[0];
  for (const l of lines.slice(1)) make("div", {}, t, null).textContent = l;
}

// ---- progress, final figures, processes, events ------------------------------------------------------------
function figures(dl, rows) {
  dl.replaceChildren();
  for (const [k, v, id] of rows) {
    make("dt", {}, dl, null).textContent = k;
    const dd = make("dd", id ? {id} : {}, dl, null);
    dd.textContent = v;
  }
}

function drawProgress() {
  const run = state.run, sc = state.scene;
  const badge = $("status");
  setText(badge, run.status);
  badge.className = `badge ${run.status}`;
  const oracle = run.oracle ? (run.oracle.best_cost === null ? run.oracle.method : `${fmt(run.oracle.best_cost)} (${run.oracle.method})`) : "computing…";
  let rows;
  if (replaying() && at !== null && !latest()) {
    const b = state.chart[String(at)], tick = bucketEnd(at), avg = state.avg[String(at)];
    rows = [["tick", `${count(tick)} of ${count(run.total)}`, "tick"], ["phase", tick < sc.learn_steps ? "learn" : "eval", "phase"],
            ["cost, mean of the bucket", b ? fmt(b[0]) : "–"], [`${tick < sc.learn_steps ? "learn" : "eval"} avg so far`, fmt(avg), "phase-avg"],
            ["oracle's bound", oracle]];
  } else {
    const last = lastBucket();
    rows = [["tick", run.tick === null ? "none yet" : `${count(run.tick)} of ${count(run.total)}`, "tick"],
            ["phase", run.phase || "–", "phase"], ["ticks/s", run.rate === null ? "–" : fmt(run.rate, 4), "rate"],
            ["time to go", run.status === "live" ? duration(run.eta) : "–", "eta"],
            ["cost, recent mean", last ? fmt(last[0]) : "–", "cost"]];
    if (replaying()) rows.push([`${run.phase || "eval"} avg`, fmt(state.avg[String(nBuckets() - 1)]), "phase-avg"]);
    rows.push(["oracle's bound", oracle, "oracle"], ["grid · algorithm", `${sc.grid} · ${sc.algorithm}`]);
  }
  if (run.note) rows.push(["note", run.note]);
  figures($("progress"), rows);
  const fin = run.final;
  $("final-panel").hidden = !fin;
  if (fin) {
    figures($("final"), [["eval avg cost", fmt(fin.eval_avg_cost, 6), "final-eval"], ["learn avg cost", fmt(fin.learn_avg_cost, 6)],
                         ["ticks/s", fmt(fin.ticks_per_second)], ["wall time", duration(fin.wall_seconds)],
                         ["held ticks", count(fin.held_ticks)], ["cost_series_sha256", (fin.cost_series_sha256 || "").slice(0, 16) + "…"],
                         ...fin.may_differ.map((m) => ["may differ", m])]);
  }
}

function lastBucket() {
  const keys = Object.keys(state.chart).map(Number).sort((a, b) => a - b);
  return keys.length ? state.chart[String(keys[keys.length - 1])] : null;
}

function drawMembers() {
  const panel = $("members"), procs = state.procs, dists = state.scene.nodes.filter((n) => n.kind === "D");
  panel.replaceChildren();
  const others = Object.keys(procs).filter((w) => !w.startsWith("node/"));
  const counts = {up: 0, holding: 0, away: 0};
  for (const d of dists) counts[nodeStatus(d.id)] += 1;
  make("div", {class: "summary", id: "member-counts"}, panel, null).textContent =
    `${dists.length} distributors: ${counts.up} up · ${counts.holding} holding · ${counts.away} away`;
  const grid = make("div", {class: "members"}, panel, null);
  const row = (who, s, extra) => {
    make("span", {}, grid, null).textContent = who;
    make("span", {class: `status ${s}`, "data-who": who}, grid, null).textContent = s;
    make("span", {}, grid, null).textContent = extra;
  };
  for (const w of others) row(w, procs[w], "");
  // Every distributor on a small grid; on a big one only those that are not up.
  for (const d of dists) {
    const s = nodeStatus(d.id), a = latest() ? age((state.nodes[d.id] || {}).last) : null;
    if (dists.length <= 16 || s !== "up") row(`node/${d.id}`, s, a === null ? "" : `last message ${a.toFixed(1)} s ago`);
  }
}

function drawEvents() {
  const ol = $("events"), limit = at === null || latest() ? Infinity : bucketEnd(at);
  const shown = state.events.filter((e) => e.tick === null || e.tick <= limit).slice(-EVENTS_SHOWN).reverse();
  const key = `${shown.length}:${shown.length ? shown[0].seq : 0}`;
  if (ol.dataset.key === key) return;
  ol.dataset.key = key;
  ol.replaceChildren();
  for (const e of shown) {
    const li = make("li", {"data-kind": e.kind}, ol, null);
    make("span", {class: "t"}, li, null).textContent = e.tick === null ? "" : `tick ${count(e.tick)}`;
    make("span", {class: `kind ${e.kind}`}, li, null).textContent = e.kind;
    make("span", {}, li, null).textContent = `${e.who} ${e.text}`.trim();
  }
}

// ---- the chart ---------------------------------------------------------------------------------------------
const CH = {w: 440, h: 210, l: 44, r: 10, t: 14, b: 30};

function drawChart() {
  const svg = $("chart"), run = state.run, sc = state.scene;
  svg.replaceChildren();
  const pts = Object.entries(state.chart).map(([b, v]) => [Number(b), v[0]]).filter(([, m]) => m !== null).sort((a, b) => a[0] - b[0]);
  const oracle = run.oracle && run.oracle.best_cost !== null ? run.oracle.best_cost : null;
  const pos = pts.map(([, m]) => m).concat(oracle ? [oracle] : []).filter((m) => m > 0);
  const lo = Math.floor(Math.log10(pos.length ? Math.min(...pos) : 0.1)), hi = Math.max(lo + 1, Math.ceil(Math.log10(pos.length ? Math.max(...pos) : 100)));
  const X = (tick) => CH.l + (CH.w - CH.l - CH.r) * tick / Math.max(1, run.total);
  const Y = (v) => CH.h - CH.b - (CH.h - CH.t - CH.b) * (Math.log10(Math.max(v, 10 ** lo)) - lo) / (hi - lo);
  for (let e = lo; e <= hi; e++) {
    make("line", {x1: CH.l, x2: CH.w - CH.r, y1: Y(10 ** e), y2: Y(10 ** e), class: "gridline"}, svg);
    make("text", {x: CH.l - 4, y: Y(10 ** e) + 3, "text-anchor": "end", class: "tick-label"}, svg).textContent = fmt(10 ** e, 1);
  }
  for (const f of [0, 0.25, 0.5, 0.75, 1]) {
    const tick = Math.round(f * run.total);
    make("text", {x: X(tick), y: CH.h - CH.b + 13, "text-anchor": f === 0 ? "start" : f === 1 ? "end" : "middle", class: "tick-label"}, svg).textContent = ticks(tick);
  }
  make("text", {x: (CH.l + CH.w) / 2, y: CH.h - 3, "text-anchor": "middle", class: "tick-label"}, svg).textContent = `tick (each point: the mean of ${run.bucket} ticks)`;
  make("line", {x1: CH.l, x2: CH.l, y1: CH.t, y2: CH.h - CH.b, class: "axis"}, svg);
  make("line", {x1: CH.l, x2: CH.w - CH.r, y1: CH.h - CH.b, y2: CH.h - CH.b, class: "axis"}, svg);
  if (sc.learn_steps > 0 && sc.eval_steps > 0) {
    make("line", {x1: X(sc.learn_steps), x2: X(sc.learn_steps), y1: CH.t, y2: CH.h - CH.b, class: "phase-line"}, svg);
    // Each phase's name on its side of the line, where it fits.
    if (X(sc.learn_steps) + 26 < CH.w) make("text", {x: X(sc.learn_steps) + 3, y: CH.t - 3, class: "tick-label"}, svg).textContent = "eval";
    if (X(sc.learn_steps) - 30 > CH.l) make("text", {x: X(sc.learn_steps) - 3, y: CH.t - 3, "text-anchor": "end", class: "tick-label"}, svg).textContent = "learn";
  }
  let d = "", prev = null;
  for (const [b, m] of pts) {
    d += `${prev !== null && b === prev + 1 ? "L" : "M"}${X(bucketEnd(b) + 1).toFixed(1)},${Y(m).toFixed(1)}`;
    prev = b;
  }
  make("path", {d, class: "curve", id: "curve"}, svg);
  if (oracle !== null) {
    make("line", {x1: CH.l, x2: CH.w - CH.r, y1: Y(oracle), y2: Y(oracle), class: "oracle"}, svg);
    make("text", {x: CH.w - CH.r - 2, y: Y(oracle) - 3, "text-anchor": "end", class: "oracle-label"}, svg).textContent =
      `oracle's bound ${fmt(oracle, 3)}${oracle < 10 ** lo ? " (below the axis)" : ""}`;
  }
  if (replaying() && at !== null) make("line", {x1: X(bucketEnd(at) + 1), x2: X(bucketEnd(at) + 1), y1: CH.t, y2: CH.h - CH.b, class: "cursor"}, svg);
}

// ---- the replay --------------------------------------------------------------------------------------------
function drawReplay() {
  const show = replaying();
  $("replay").hidden = !show;
  if (!show) { at = null; return; }
  const s = $("slider"), max = nBuckets() - 1;
  if (Number(s.max) !== max) s.max = String(max);
  if (at === null) { at = max; s.value = String(max); }
  setText($("at"), `tick ${count(bucketEnd(at))}`);
}

function setupReplay() {
  $("slider").addEventListener("input", (e) => { at = Number(e.target.value); stop(); redraw(); });
  $("play").addEventListener("click", () => {
    if (playing) { stop(); return; }
    const max = nBuckets() - 1, step = Math.max(1, Math.round(max / 200));  // about ten seconds end to end
    if (at === null || at >= max) at = 0;
    $("play").textContent = "pause";
    playing = setInterval(() => {
      at = Math.min(max, at + step);
      $("slider").value = String(at);
      if (at >= max) stop();
      redraw();
    }, 50);
  });
}
function stop() { if (playing) clearInterval(playing); playing = null; $("play").textContent = "play"; }

function draw() {
  if (!state) return;
  drawReplay();
  drawGrid();
  drawProgress();
  drawChart();
  drawMembers();
  drawEvents();
  tipText();
}

setupReplay();
setInterval(redraw, 1000);  // ages of the last messages go on growing between deltas
connect();
