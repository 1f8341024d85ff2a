// The operator's page: state and camera pushed by server-sent events, commands by POST.
// All text from the cell is set with textContent (recipe names and reasons come from YAML).
"use strict";

const $ = (sel) => document.querySelector(sel);
const HDR = {"Content-Type": "application/json", "X-Cell-Request": "1"};
const COLOURS = {new: "#999999", queued: "#0072b2", assigned: "#e69f00", picked: "#009e73", missed: "#cc79a7"};
let session = {operator: false, commands: false};
let last = null;          // the latest status
let frame = null;         // {seq, overlay, belt_view}
let image = null;         // the latest camera picture (an Image)
let recipes = [];         // [{file, text}]

function el(tag, text, cls) {
  const e = document.createElement(tag);
  if (text !== undefined) e.textContent = text;
  if (cls) e.className = cls;
  return e;
}

function say(text, bad) {
  const m = $("#message");
  m.textContent = text;
  m.className = bad ? "bad" : "good";
  m.hidden = !text;
}

async function post(url, body, method) {
  const r = await fetch(url, {method: method || "POST", headers: HDR, body: JSON.stringify(body || {}),
                              credentials: "same-origin"});
  let data = {};
  try { data = await r.json(); } catch (e) { data = {ok: false, error: `HTTP ${r.status}`}; }
  return {status: r.status, data};
}

async function command(cmd, args) {
  const {data} = await post("/api/command", {cmd, args: args || {}});
  if (data.ok) say((data.result && data.result.message) || `${cmd}: done`);
  else say(data.error || `${cmd} failed`, true);
  return data;
}

// ---------------------------------------------------------------- session
async function refreshSession() {
  const r = await fetch("/api/session", {credentials: "same-origin"});
  session = await r.json();
  $("#login-box").hidden = session.operator || !session.commands;
  $("#logout").hidden = !session.operator;
  document.querySelectorAll(".op").forEach((b) => {
    b.disabled = !session.operator;
    b.title = session.operator ? "" : (session.commands ? "log in with the operator token first"
                                                        : "commands are off: web.token_file is not set");
  });
}

async function login() {
  const {data} = await post("/api/login", {token: $("#login-token").value});
  $("#login-token").value = "";
  say(data.ok ? "logged in as operator" : data.error, !data.ok);
  await refreshSession();
}

// ---------------------------------------------------------------- live state
function showStatus(st) {
  last = st;
  $("#cell-name").textContent = (st.cell && st.cell.name) || "cell";
  const badge = $("#state");
  badge.textContent = st.state;
  badge.dataset.state = st.state;
  $("#pick").textContent = st.state === "run" ? `pick: ${st.pick} · ${st.targets} targets` : "";
  const f = $("#fault");
  if (st.fault) {
    f.textContent = "";
    f.append(el("strong", `Fault: ${st.fault.reason}`), el("span", ` — ${st.fault.detail}. `),
             el("span", st.fault.advice));
  }
  f.hidden = !st.fault;
  const tb = $("#devices tbody");
  tb.textContent = "";
  for (const [name, d] of Object.entries(st.devices || {})) {
    const tr = el("tr");
    tr.append(el("td", name), el("td", d.health, `h-${d.health}`), el("td", reading(name, d)));
    tb.append(tr);
  }
  const robots = st.robots || [];  // a line of robots: each one's own pick, counts and state
  $("#robots-box").hidden = robots.length < 2;
  const rb = $("#robots tbody");
  rb.textContent = "";
  for (const r of robots.length > 1 ? robots : []) {
    const tr = el("tr");
    const state = r.fault ? `stopped: ${r.fault.reason} — ${r.fault.detail}` : "sorting";
    tr.append(el("td", r.name), el("td", r.pick), el("td", `${r.picks_ok} / ${r.picks_failed}`),
              el("td", state, r.fault ? "bad" : "good"));
    rb.append(tr);
  }
  const s = st.scan;
  $("#scan").textContent = `period ${s.period_ms} ms · ${s.cycles} scans · lateness p50 ${s.lateness_us.p50.toFixed(0)} `
    + `p99 ${s.lateness_us.p99.toFixed(0)} µs · scan p99 ${s.scan_us.p99.toFixed(0)} µs · overruns ${s.overruns}`;
  const ol = $("#picks");
  ol.textContent = "";
  for (const p of (st.last_picks || []).slice().reverse()) {
    ol.append(el("li", `${p.category}: ${p.result}${p.reason ? " — " + p.reason : ""}`, p.result === "ok" ? "good" : "bad"));
  }
  drawBelt(st.belt_view, st.devices && st.devices.robot);
  showGuide(st);
}

function reading(name, d) {
  const n = (v, k) => (typeof v === "number" ? v.toFixed(k) : "");
  if (name === "robot") return `x ${n(d.x, 1)} y ${n(d.y, 1)} z ${n(d.z, 1)} mm r ${n(d.r, 1)}°${d.moving ? " moving" : ""}`;
  if (name === "encoder") return `count ${n(d.count, 0)}`;
  if (name === "conveyor") return `${d.running ? "running" : "stopped"} ${n(d.freq_pct, 0)} %${d.fault_code ? " fault " + d.fault_code : ""}`;
  if (name === "vision") return `${n(d.fps, 1)} fps · ${d.frames} frames${d.error ? " · " + d.error : ""}`;
  if (name === "gripper") return `${n(d.position_mm, 1)} mm ${d.holding ? "holding" : ""}`;
  if (name === "vacuum") return `${d.valve_on ? "on" : "off"} ${n(d.pressure_kpa, 0)} kPa`;
  if (name === "safety") return d.estop ? "E-STOP pressed" : (d.guard_closed ? "ok" : "guard open");
  return "";
}

function drawBelt(view, robot) {
  const svg = $("#belt");
  svg.textContent = "";
  const ns = "http://www.w3.org/2000/svg";
  const add = (tag, attrs, text) => {
    const e = document.createElementNS(ns, tag);
    for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    svg.append(e);
    return e;
  };
  if (!view) { add("text", {x: 10, y: 90}, "no belt tracking (not calibrated, or synthetic targets)"); return; }
  // along the belt: from the most upstream target (the camera's view) to past the downstream line
  const xs = view.targets.map((t) => t.bx_mm);
  const x0 = Math.min(view.upstream_mm - 300, ...xs) - 50, x1 = Math.max(view.downstream_mm + 100, ...xs) + 50;
  const W = 400, H = 180;
  const sx = (x) => ((x - x0) / (x1 - x0)) * W, sy = (y) => H / 2 - y * (H / 700);
  add("rect", {x: 0, y: sy(300), width: W, height: sy(-300) - sy(300), class: "belt"});
  add("rect", {x: sx(view.upstream_mm), y: 0, width: sx(view.downstream_mm) - sx(view.upstream_mm), height: H, class: "window"});
  add("text", {x: sx(view.upstream_mm) + 3, y: 12, class: "small"}, "pick window");
  for (const t of view.targets) {
    const c = add("circle", {cx: sx(t.bx_mm), cy: sy(t.by_mm), r: t.picking ? 9 : 6,
                             fill: COLOURS[t.state] || "#333", class: t.picking ? "picking" : ""});
    const tip = document.createElementNS(ns, "title");
    tip.textContent = `T${t.id} ${t.label} ${t.state} (${(t.confidence * 100).toFixed(0)} %)`;
    c.append(tip);
  }
  $("#belt-caption").textContent = `${view.targets.length} tracked · belt ${view.speed_mm_s.toFixed(0)} mm/s · `
    + Object.entries(COLOURS).map(([k]) => k).join(" / ") + " · ringed: being picked";
}

// ---------------------------------------------------------------- camera
function showFrame(f) {
  frame = f;
  const img = new Image();
  img.onload = () => { image = img; drawCamera(); };
  img.src = `/api/frame.jpg?seq=${f.seq}`;
}

function drawCamera() {
  const cv = $("#camera");
  if (!image || !frame) return;
  const ov = frame.overlay || {};
  cv.width = image.naturalWidth;
  cv.height = image.naturalHeight;
  const g = cv.getContext("2d");
  g.drawImage(image, 0, 0);
  const k = ov.scale || 1;  // the overlay is in full-size pixels, the picture is scaled
  const tracked = new Map();
  for (const t of ((frame.belt_view && frame.belt_view.targets) || [])) if (t.track_id) tracked.set(t.track_id, t);
  g.lineWidth = 2;
  g.font = "13px sans-serif";
  let shown = 0, marked = 0;
  for (const d of (ov.raw || [])) {
    const w = (d.w || 0) * k, h = (d.h || 0) * k, u = d.u * k, v = d.v * k;
    const t = d.track_id ? tracked.get(d.track_id) : undefined;
    const colour = t ? (t.picking ? "#d55e00" : (COLOURS[t.state] || "#56b4e9")) : "#56b4e9";
    const taken = d.track_id > 0;  // the filter took it (0: rejected — belt edge, low confidence, size)
    g.save();
    g.translate(u, v);
    g.rotate(((d.angle_deg || 0) * Math.PI) / 180);
    g.strokeStyle = taken ? "#56b4e9" : "#9a9a9a";
    g.setLineDash(taken ? [] : [6, 4]);
    g.lineWidth = 2;
    g.strokeRect(-w / 2, -h / 2, w, h);
    g.restore();
    if (taken) {
      label(g, `${d.label} ${(d.confidence * 100).toFixed(0)}%`, u - w / 2, v - h / 2 - 4, "#56b4e9");
      shown++;
    }
    if (t) {  // the cell tracks it: its target number and state; the one being picked ringed
      g.beginPath();
      g.arc(u, v, t.picking ? 16 : 10, 0, 2 * Math.PI);
      g.strokeStyle = colour;
      g.lineWidth = t.picking ? 4 : 3;
      g.stroke();
      label(g, `T${t.id} ${t.state}${t.picking ? " ← picking" : ""}`, u + 12, v + 18, "#ffffff", colour);
      marked++;
    }
  }
  $("#camera-caption").textContent = `frame ${frame.seq} · ${shown} detections (dashed: passed over) · ${marked} tracked targets in view`;
}

function label(g, text, x, y, colour, background) {
  const w = g.measureText(text).width;
  g.fillStyle = background || "rgba(0,0,0,0.6)";
  g.fillRect(x, y - 13, w + 6, 17);
  g.fillStyle = colour;
  g.fillText(text, x + 3, y);
}

// ---------------------------------------------------------------- calibration
function showGuide(st) {
  const gd = st.guide || {};
  const cal = st.calibration || {};
  const inCal = String(st.state).startsWith("calibrate_");
  $("#calib-step").textContent = inCal ? `Calibration — ${st.state.replace("calibrate_", "step ")} of 3`
                                       : (cal.step === "done" ? "Calibration — touches done" : "Calibration");
  $("#calib-text").textContent = gd.text || (st.state === "idle" ? "Begin starts step 1 (the cell must be idle)."
                                                                  : `Calibration starts from idle; the cell is ${st.state}.`);
  $("#calib-progress").textContent = gd.progress || "";
  const ch = $("#calib-check");
  ch.textContent = "";
  if (gd.check) {
    ch.append(el("p", gd.check.ok ? "upstream touches check: ok — press Next step"
                                   : "upstream touches check FAILED (the board must not move; redo):", gd.check.ok ? "good" : "bad"));
    for (const p of gd.check.problems) ch.append(el("p", p, "bad"));
  }
  const res = $("#calib-result");
  res.textContent = "";
  if (gd.result) {
    res.append(el("p", `touches done: E0 ${gd.result.e0}, E1 ${gd.result.e1}, E2 ${gd.result.e2}; `
      + `${gd.result.upstream} upstream, ${gd.result.downstream} downstream. Solve and store them with `
      + "`cell calibrate solve LOG --write` (the guide writes LOG).", "good"));
  }
  const ref = st.last_refusal;
  $("#calib-refusal").textContent = ref ? `last refused: ${ref.what}: ${ref.reason}` : "";
  $("#calib-begin").hidden = inCal;
  for (const id of ["#calib-capture", "#calib-next", "#calib-abort"]) $(id).hidden = !inCal;
  $("#calib-capture").hidden = st.state !== "calibrate_1";
  document.querySelectorAll(".touch").forEach((b) => { b.hidden = !(st.state === "calibrate_2" || st.state === "calibrate_3"); });
}

// ---------------------------------------------------------------- recipes
async function loadRecipes(keep) {
  const r = await fetch("/api/recipes", {credentials: "same-origin"});
  const data = await r.json();
  recipes = data.files;
  const sel = $("#recipe-file");
  const was = keep ? sel.value : "";
  sel.textContent = "";
  for (const f of recipes) sel.append(el("option", f.file));
  if (was) sel.value = was;
  showRecipe();
}

function showRecipe() {
  const f = recipes.find((x) => x.file === $("#recipe-file").value) || recipes[0];
  $("#recipe-text").value = f ? f.text : "";
  numberLines();
  showProblems(null);
}

function numberLines(bad) {
  const n = $("#recipe-text").value.split("\n").length;
  const pre = $("#recipe-lines");
  pre.textContent = "";
  for (let i = 1; i <= n; i++) pre.append(el("span", `${i}\n`, bad && bad.has(i) ? "badline" : ""));
}

function showProblems(problems) {
  const ul = $("#recipe-problems");
  ul.textContent = "";
  if (problems === null) { ul.append(el("li", "none checked yet", "muted")); numberLines(); return; }
  if (!problems.length) { ul.append(el("li", "no problems", "good")); numberLines(); return; }
  const bad = new Set();
  for (const p of problems) {
    if (p.file === $("#recipe-file").value) bad.add(p.line);
    const li = el("li", `${p.file} line ${p.line}, column ${p.column}: ${p.option}: ${p.rule}`, "bad");
    li.dataset.line = p.line;
    li.addEventListener("click", () => selectLine(p.line));
    ul.append(li);
  }
  numberLines(bad);
}

function selectLine(line) {
  const ta = $("#recipe-text");
  const lines = ta.value.split("\n");
  const start = lines.slice(0, line - 1).reduce((a, l) => a + l.length + 1, 0);
  ta.focus();
  ta.setSelectionRange(start, start + (lines[line - 1] || "").length);
}

async function checkRecipe(save) {
  const name = $("#recipe-file").value;
  const url = save ? `/api/recipes/${encodeURIComponent(name)}` : `/api/recipes/${encodeURIComponent(name)}/check`;
  const {status, data} = await post(url, {text: $("#recipe-text").value}, save ? "PUT" : "POST");
  showProblems(data.problems || []);
  const st = $("#recipe-status");
  if (save && data.ok) {
    st.textContent = (data.result && data.result.message) || "saved";
    st.className = "good";
    await loadRecipes(true);
  } else if (!data.ok) {
    st.textContent = data.error || `HTTP ${status}`;
    st.className = "bad";
  } else {
    st.textContent = "valid (not saved)";
    st.className = "good";
  }
}

// ---------------------------------------------------------------- statistics
async function loadStats() {
  const r = await fetch(`/api/stats?last_s=${$("#stats-period").value}`, {credentials: "same-origin"});
  const data = await r.json();
  const box = $("#charts");
  if (!data.ok) { $("#stats-summary").textContent = data.error; box.textContent = ""; return; }
  const s = data.summary;
  const pct = (v) => (v === null || v === undefined ? "-" : (100 * v).toFixed(1) + " %");
  $("#stats-summary").textContent = `detected ${s.detected} · attempted ${s.attempted} · succeeded ${s.succeeded} · `
    + `ω̄ ${pct(s.omega_bar)} · success ${pct(s.success_rate)} · η ${s.eta_per_hour === null ? "-" : s.eta_per_hour.toFixed(0)} /h`;
  box.textContent = "";
  for (const [name, svg] of Object.entries(data.charts || {})) {
    const fig = el("figure", undefined, "chart");
    fig.dataset.chart = name;
    fig.innerHTML = svg;  // our own server's SVG; its text is escaped there
    box.append(fig);
  }
}

// ---------------------------------------------------------------- wiring
function tab(name) {
  document.querySelectorAll(".tab").forEach((b) => b.classList.toggle("on", b.dataset.tab === name));
  document.querySelectorAll(".panel").forEach((p) => { p.hidden = p.id !== `tab-${name}`; });
  if (name === "recipes" && !recipes.length) loadRecipes(false);
  if (name === "statistics") loadStats();
}

function connect() {
  const es = new EventSource("/api/events");
  es.addEventListener("status", (e) => showStatus(JSON.parse(e.data)));
  es.addEventListener("frame", (e) => showFrame(JSON.parse(e.data)));
  es.onerror = () => { $("#state").textContent = "reconnecting…"; };
}

window.addEventListener("DOMContentLoaded", async () => {
  document.querySelectorAll(".tab").forEach((b) => b.addEventListener("click", () => tab(b.dataset.tab)));
  $("#login").addEventListener("click", login);
  $("#login-token").addEventListener("keydown", (e) => { if (e.key === "Enter") login(); });
  $("#logout").addEventListener("click", async () => { await post("/api/logout", {}); await refreshSession(); });
  for (const c of ["start", "stop", "reset"]) $(`#${c}`).addEventListener("click", () => command(c));
  $("#calib-begin").addEventListener("click", () => command("calibrate", {action: "begin"}));
  $("#calib-capture").addEventListener("click", () => command("calibrate", {action: "capture"}));
  $("#calib-next").addEventListener("click", () => command("calibrate", {action: "next"}));
  $("#calib-abort").addEventListener("click", () => command("calibrate", {action: "abort"}));
  document.querySelectorAll(".touch").forEach((b) => b.addEventListener("click",
    () => command("calibrate", {action: "touch", n: Number(b.dataset.n)})));
  $("#recipe-file").addEventListener("change", showRecipe);
  $("#recipe-text").addEventListener("input", () => numberLines());
  $("#recipe-text").addEventListener("scroll", () => { $("#recipe-lines").scrollTop = $("#recipe-text").scrollTop; });
  $("#recipe-check").addEventListener("click", () => checkRecipe(false));
  $("#recipe-save").addEventListener("click", () => checkRecipe(true));
  $("#recipe-revert").addEventListener("click", () => loadRecipes(true));
  $("#stats-period").addEventListener("change", loadStats);
  setInterval(() => { if (!$("#tab-statistics").hidden) loadStats(); }, 15000);
  await refreshSession();
  connect();
});
