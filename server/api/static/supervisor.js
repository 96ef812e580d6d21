// The supervisor's page: polls GET /api/v1/supervisor/overview and draws it at full width.
//
// Sign-in: a token from the link's #token= fragment (the console's link; the fragment is removed
// at once and never sent to a server), else the one this tab signed in with, else a form.
// Figures are drawn on canvases here (no library, no network): "PNG" saves a canvas through
// canvas.toBlob, "CSV" the numbers behind it. window.racSupervisor exposes the last update's
// timings for the bench (bench/bench_supervisor.py) and the tests.
"use strict";

const API = "/api/v1/supervisor/overview";
const TOKEN_KEY = "rac-supervisor-token";
const params = new URLSearchParams(location.search);
const REFRESH_MS = Math.max(200, Number(params.get("refresh")) || 2000); // ?refresh=ms
const COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
                 "#bcbd22", "#17becf"];

const state = { token: null, timer: null, data: null, shown: {} };
const stats = { updates: 0, lastUpdateMs: null, lastFetchMs: null, lastRenderMs: null, errors: 0, status: null };
window.racSupervisor = stats;

const $ = (id) => document.getElementById(id);
const esc = (v) => String(v ?? "").replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
const pct = (r) => (r == null ? "–" : `${(100 * r.estimate).toFixed(0)}% [${(100 * r.low).toFixed(0)}–${(100 * r.high).toFixed(0)}]`);
const num = (v, d = 2) => (v == null ? "–" : Number(v).toFixed(d));
const colour = (i) => COLOURS[i % COLOURS.length];

// -- sign-in -------------------------------------------------------------------------------------

function takeToken() {
  const m = location.hash.match(/(?:^#|&)token=([^&]+)/);
  if (m) {
    sessionStorage.setItem(TOKEN_KEY, decodeURIComponent(m[1]));
    history.replaceState(null, "", location.pathname + location.search);
  }
  return sessionStorage.getItem(TOKEN_KEY);
}

function showSignIn(message) {
  clearTimeout(state.timer);
  $("main").hidden = true;
  $("refused").hidden = true;
  $("signin").hidden = false;
  $("sign-out").hidden = true;
  $("signin-error").textContent = message || "";
}

function signOut() {
  sessionStorage.removeItem(TOKEN_KEY);
  state.token = null;
  state.shown = {};
  drawnExperiments.clear();
  Object.assign(study, { list: [], pick: null, shownAt: null, report: null });
  showSignIn("Signed out.");
}

$("signin-form").addEventListener("submit", (e) => {
  e.preventDefault();
  const token = $("token").value.trim();
  if (!token) { $("signin-error").textContent = "Paste a token first."; return; }
  sessionStorage.setItem(TOKEN_KEY, token);
  state.token = token;
  $("token").value = "";
  poll();
});
$("sign-out").addEventListener("click", signOut);

// Back to the console: a tab the console's link opened (one history entry) closes, which brings
// the console's own tab, still signed in, to the front; otherwise the link opens the console here.
$("to-console").addEventListener("click", (e) => {
  if (history.length > 1) return;
  e.preventDefault();
  const href = $("to-console").href;
  window.close();
  setTimeout(() => { location.href = href; }, 200);
});

// -- polling ---------------------------------------------------------------------------------------

async function poll() {
  clearTimeout(state.timer);
  if (!state.token) { showSignIn(); return; }
  const t0 = performance.now();
  let response;
  try {
    response = await fetch(API, { headers: { Authorization: `Bearer ${state.token}` }, cache: "no-store" });
  } catch (err) {
    stats.errors += 1;
    $("updated").textContent = `server unreachable (${err.message}); retrying`;
    state.timer = setTimeout(poll, REFRESH_MS);
    return;
  }
  stats.status = response.status;
  if (response.status === 401) { sessionStorage.removeItem(TOKEN_KEY); state.token = null; showSignIn((await message(response)) || "Unknown or revoked token."); return; }
  if (response.status === 403) { refuse(await message(response)); return; }
  if (!response.ok) {
    stats.errors += 1;
    $("updated").textContent = `overview failed: ${response.status} ${await message(response)}; retrying`;
    state.timer = setTimeout(poll, REFRESH_MS);
    return;
  }
  const data = await response.json();
  const t1 = performance.now();
  render(data);
  if (data.studies.length || study.list.length) await pollStudies();
  const t2 = performance.now();
  Object.assign(stats, { updates: stats.updates + 1, lastFetchMs: t1 - t0, lastRenderMs: t2 - t1, lastUpdateMs: t2 - t0 });
  state.timer = setTimeout(poll, REFRESH_MS);
}

async function message(response) {
  try { return (await response.json()).message || ""; } catch (e) { return ""; }
}

function refuse(text) {
  $("main").hidden = true;
  $("signin").hidden = true;
  $("sign-out").hidden = false;
  $("refused").hidden = false;
  $("refused").innerHTML = `<b>Refused.</b> ${esc(text)}<br>This page is for supervisors and admins; operators work in the console.`;
}

// -- rendering ---------------------------------------------------------------------------------------

function render(data) {
  state.data = data;
  $("signin").hidden = true;
  $("refused").hidden = true;
  $("main").hidden = false;
  $("sign-out").hidden = false;
  $("who").textContent = `${data.viewer.name} (${data.viewer.role})`;
  $("updated").textContent = `updated ${new Date(data.generated_at).toLocaleTimeString()}`;
  $("to-console").href = data.console_url;
  renderStations(data.stations);
  // the database part changes slowly: redraw it only when it changed
  changed("experiments", data.experiments, () => {
    renderExperiments(data.experiments);
    drawFigures(data.experiments, data.curve_x);
  });
  changed("studies", data.studies, () => renderStudies(data.studies));
  changed("admin", [data.users, data.tokens], () => renderAdmin(data.users, data.tokens));
}

function changed(key, value, draw) {
  const text = JSON.stringify(value);
  if (state.shown[key] === text) return;
  state.shown[key] = text;
  draw();
}

function clock(s) {
  const m = Math.floor(s / 60);
  return `${String(m).padStart(2, "0")}:${String(Math.floor(s % 60)).padStart(2, "0")}`;
}

function stationCard(st) {
  const w = st.window;
  const trouble = st.trouble.length > 0;
  const cls = ["card", "station", st.live ? "live" : "offline", trouble ? "in-trouble" : ""].join(" ");
  const phase = st.running ? `<span class="badge phase-${esc(st.phase)}">${esc((st.phase || "").toUpperCase())}</span>` : "";
  const clutch = st.running ? `<span class="badge ${st.clutch ? "clutch-on" : ""}">clutch ${st.clutch ? "ENGAGED" : "released"}</span>` : "";
  const rows = [
    ["operator", esc(st.operator || "none assigned")],
    ["episode", st.running ? `${esc(st.episode_id)} (${esc(st.mode)}) · <span data-field="timer">${clock(st.elapsed_s)}</span> · ${st.frame} frames`
      : (st.last_outcome ? `idle · last ${esc(st.last_outcome)}` : "idle")],
    ["interventions", `<span data-field="interventions">${st.interventions}</span> this episode`],
    ["lateness p99", w ? `<span data-field="p99" class="${w.late_p99_ms != null && st.control_hz && w.late_p99_ms > 1000 / st.control_hz ? "bad" : ""}">${w.late_p99_ms == null ? "–" : w.late_p99_ms.toFixed(1) + " ms"}</span> (last ${Math.round(w.window_s)} s)` : "–"],
    ["late / dropped / stalls", w ? `<span data-field="late">${w.late_ticks}</span> / <span data-field="dropped" class="${w.dropped_ticks ? "bad" : ""}">${w.dropped_ticks}</span> / <span data-field="stalls" class="${w.stall_ticks ? "bad" : ""}">${w.stall_ticks}</span> in the last minute` : "–"],
    ["cameras", w ? `<span data-field="camera-hz">${w.camera_hz.toFixed(1)}</span> frames/s` : "–"],
    ["checkpoint", esc(st.checkpoint || "–")],
  ];
  const reasons = trouble ? `<ul class="reasons">${st.trouble.map((r) => `<li>${esc(r)}</li>`).join("")}</ul>` : "";
  return `<div class="${cls}" data-station="${st.id}" data-trouble="${trouble}" data-live="${st.live}">
    <div class="head"><span class="name">${esc(st.name)}</span>
      <span class="badge ${st.live ? "live" : ""}">${st.live ? "LIVE" : "offline"}</span>
      ${trouble ? '<span class="badge trouble">TROUBLE</span>' : ""}${phase}${clutch}</div>
    <dl>${rows.map(([k, v]) => `<dt>${k}</dt><dd>${v}</dd>`).join("")}</dl>${reasons}</div>`;
}

function renderStations(stations) {
  // in trouble first, then live, then the rest, each by id
  const order = (s) => (s.trouble.length ? 0 : s.live ? 1 : 2);
  const sorted = [...stations].sort((a, b) => order(a) - order(b) || a.id - b.id);
  $("station-cards").innerHTML = sorted.map(stationCard).join("") || "<p>No station is registered.</p>";
  const live = stations.filter((s) => s.live).length;
  const bad = stations.filter((s) => s.trouble.length).length;
  $("stations-summary").innerHTML = `${live} of ${stations.length} live` + (bad ? ` · <span class="bad">${bad} in trouble</span>` : "");
}

function meter(charged, budget) {
  const frac = budget ? Math.min(1, charged / budget) : 0;
  return `<div class="meter ${charged > budget ? "over" : ""}" title="${charged} / ${budget} frames"><span style="width:${(100 * frac).toFixed(1)}%"></span></div>`;
}

function composition(c) {
  const total = (c.demo || 0) + (c.recovery || 0) + (c.correction || 0);
  if (!total) return '<div class="stack"></div>';
  const part = (k) => `<span class="${k}" style="width:${(100 * (c[k] || 0) / total).toFixed(1)}%" title="${k} ${c[k] || 0}"></span>`;
  return `<div class="stack">${part("demo")}${part("recovery")}${part("correction")}</div>`;
}

function roundsTable(exp) {
  const rows = exp.rounds.map((r) => {
    const e = r.episodes;
    const c = r.composition;
    return `<tr data-round="${r.index}"><td>${r.index}</td><td>${esc(r.status)}</td>
      <td>${meter(r.charged, r.budget)}<span data-field="budget">${r.charged} / ${r.budget}</span>${r.overspend ? ` <span class="bad">+${r.overspend}</span>` : ""}</td>
      <td data-field="outcomes">${e.success} ✓ · ${e.failure} ✗${e.aborted ? ` · ${e.aborted} aborted` : ""}${e.incomplete ? ` · ${e.incomplete} incomplete` : ""}${e.recording ? ` · ${e.recording} recording` : ""}${e.excluded ? ` · ${e.excluded} excluded` : ""}</td>
      <td>${composition(c)}<span data-field="composition">${c.demo || 0} / ${c.recovery || 0} / ${c.correction || 0}</span></td></tr>`;
  }).join("");
  return `<table class="rounds"><tr><th>round</th><th>status</th><th>budget used (frames)</th><th>episodes</th><th>demo / recovery / correction</th></tr>${rows || '<tr><td colspan="5">no round yet</td></tr>'}</table>`;
}

function jobsTable(exp) {
  const rows = exp.jobs.map((j) => `<tr data-job="${j.id}"><td>${j.id}</td><td>${j.round_index ?? "–"}</td>
      <td class="status-${esc(j.status)}">${esc(j.status)}</td><td>${j.step == null ? "–" : j.step}</td><td>${j.loss == null ? "–" : Number(j.loss).toPrecision(3)}</td>
      <td><canvas class="spark" data-spark="${j.id}"></canvas></td></tr>` +
      (j.error ? `<tr data-job-error="${j.id}"><td colspan="6"><div class="job-error">${esc(j.error)}</div></td></tr>` : "")).join("");
  return `<table class="jobs"><tr><th>job</th><th>round</th><th>state</th><th>step</th><th>loss</th><th>loss curve</th></tr>${rows || '<tr><td colspan="6">no training job</td></tr>'}</table>`;
}

function evalsTable(exp) {
  const rows = exp.evaluations.map((ev) => `<tr data-eval="${ev.id}"><td>${ev.id}</td><td>${ev.round_index ?? "–"}</td>
      <td>${esc(ev.status)}</td><td>${ev.trials}</td><td data-field="success">${pct(ev.success)}</td>
      <td data-field="progress">${ev.progress ? `${num(ev.progress.estimate)} [${num(ev.progress.low)}–${num(ev.progress.high)}]` : "–"}</td>
      <td>${num(ev.recoveries_mean, 1)}</td>
      <td data-field="milestones">${ev.milestones.length ? ev.milestones.map((m) => `${esc(m.name)} ${pct(m)}`).join("<br>") : "–"}</td></tr>`).join("");
  return `<table class="evals"><tr><th>eval</th><th>round</th><th>status</th><th>trials</th><th>success</th><th>progress</th><th>self-rec.</th><th>milestones</th></tr>${rows || '<tr><td colspan="8">no evaluation</td></tr>'}</table>`;
}

function experimentCard(exp) {
  return `<div class="card experiment" data-experiment="${exp.id}">
      <div class="head"><span class="name">${esc(exp.name)}</span><span>${esc(exp.protocol)}</span>
        <span>task ${esc(exp.task)}</span><span>budget ${exp.round_budget} frames/round · ${exp.num_rounds} rounds</span>
        <span>${esc(exp.status)}</span>${exp.study ? `<span>study ${esc(exp.study)} · ${esc(exp.arm)}</span>` : ""}</div>
      <div class="cols"><div>${roundsTable(exp)}</div><div>${jobsTable(exp)}</div><div class="evals">${evalsTable(exp)}</div></div>
    </div>`;
}

// Only the experiments whose data changed are drawn again (a training job changes one a second).
const drawnExperiments = new Map(); // id -> [JSON drawn, element]

function renderExperiments(experiments) {
  $("experiments-summary").textContent = `${experiments.length} experiments`;
  const list = $("experiment-list");
  if (!experiments.length) { list.innerHTML = "<p>No experiment yet.</p>"; drawnExperiments.clear(); return; }
  if (!drawnExperiments.size) list.innerHTML = "";
  const ids = new Set(experiments.map((e) => e.id));
  for (const [id, [, el]] of drawnExperiments) if (!ids.has(id)) { el.remove(); drawnExperiments.delete(id); }
  let previous = null;
  const drawn = [];
  for (const exp of experiments) {
    const text = JSON.stringify(exp);
    let entry = drawnExperiments.get(exp.id);
    if (!entry || entry[0] !== text) {
      const holder = document.createElement("div");
      holder.innerHTML = experimentCard(exp);
      const el = holder.firstElementChild;
      if (entry) entry[1].replaceWith(el);
      entry = [text, el];
      drawnExperiments.set(exp.id, entry);
      drawn.push([exp, el]);
    }
    const el = entry[1];  // keep the server's order
    if (previous ? previous.nextElementSibling !== el : list.firstElementChild !== el) {
      previous ? previous.after(el) : list.prepend(el);
    }
    previous = el;
  }
  for (const [exp, el] of drawn) {  // in the page now: the sparklines can take their size
    for (const job of exp.jobs) {
      const c = el.querySelector(`canvas[data-spark="${job.id}"]`);
      if (c) sparkline(c, job.losses);
    }
  }
}

function renderStudies(studies) {
  $("study-list").innerHTML = studies.map((st) => `<div class="card study" data-study="${esc(st.name)}">
    <b>${esc(st.name)}</b> · <span data-field="study-progress">${st.done} / ${st.total}</span> rounds done ${meter(st.done, st.total)}
    <table><tr><th>arm</th><th>experiment</th><th>rounds</th><th>newest success</th></tr>${st.arms.map((a) => `<tr data-arm="${esc(a.arm)}">
      <td>${esc(a.arm)}</td><td>${a.experiment_id}</td><td>${a.rounds_done} / ${a.rounds_total}</td><td>${pct(a.newest_success)}</td></tr>`).join("")}</table></div>`).join("")
    || "<p>No study in the database (<code>rac study run</code> makes one).</p>";
}

function renderAdmin(users, tokens) {
  $("admin").hidden = users == null;
  if (users == null) return;
  $("users-table").innerHTML = `<tr><th>user</th><th>role</th><th>active</th></tr>` +
    users.map((u) => `<tr data-user="${u.id}"><td>${esc(u.name)}</td><td>${esc(u.role)}</td><td>${u.is_active ? "yes" : "no"}</td></tr>`).join("");
  $("tokens-table").innerHTML = `<tr><th>token</th><th>user</th><th>name</th><th>created</th><th>last used</th><th>state</th></tr>` +
    tokens.map((t) => `<tr data-token="${t.id}"><td>${t.id}</td><td>${esc(t.user)}</td><td>${esc(t.name)}</td>
      <td>${esc(t.created_at.slice(0, 19))}</td><td>${esc((t.last_used_at || "–").slice(0, 19))}</td><td>${t.revoked ? "revoked" : "active"}</td></tr>`).join("");
}

// -- figures -----------------------------------------------------------------------------------------

function niceTicks(lo, hi, n = 6) {
  if (!(hi > lo)) { hi = lo + 1; }
  const raw = (hi - lo) / n;
  const mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => s >= raw) || 10 * mag;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + 1e-9 * step; v += step) out.push(Number(v.toPrecision(12)));
  return out;
}

function setup(canvas) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth || 600, h = canvas.clientHeight || 300;
  canvas.width = Math.round(w * dpr);
  canvas.height = Math.round(h * dpr);
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.fillStyle = "#fff";
  ctx.fillRect(0, 0, w, h);
  ctx.font = "12px system-ui, sans-serif";
  return { ctx, w, h };
}

// A line chart: series [{label, colour, points: [{x, y, lo, hi, tag}], line, dots, dash}]; bands where
// lo/hi are given; line: false draws the points only (a scatter), dots: false the line only.
// xAxis {lo, hi, ticks: [[value, label]]}: the server's axis (server.training.curves.nice_axis) instead of one
// from the points.
function lineChart(canvas, { series, title, xLabel, yLabel, yMin, yMax, logY, xAxis }) {
  const { ctx, w, h } = setup(canvas);
  const pad = { l: 64, r: 16, t: 28, b: 44 };
  const pts = series.flatMap((s) => s.points);
  ctx.fillStyle = "#1f2328";
  ctx.font = "bold 13px system-ui, sans-serif";
  ctx.fillText(title, pad.l, 18);
  ctx.font = "12px system-ui, sans-serif";
  if (!pts.length) { ctx.fillStyle = "#57606a"; ctx.fillText("no data yet", w / 2 - 30, h / 2); return; }
  const fy = logY ? (v) => Math.log10(Math.max(v, 1e-12)) : (v) => v;
  let x0 = xAxis ? xAxis.lo : Math.min(...pts.map((p) => p.x)), x1 = xAxis ? xAxis.hi : Math.max(...pts.map((p) => p.x));
  if (x1 === x0) { const s = Math.abs(x0) * 0.5 || 1; x0 -= s; x1 += s; }  // one point: a span around it
  let y0 = yMin ?? Math.min(...pts.map((p) => fy(p.lo ?? p.y))), y1 = yMax ?? Math.max(...pts.map((p) => fy(p.hi ?? p.y)));
  if (y1 === y0) { y0 -= 0.5; y1 += 0.5; }
  const X = (v) => pad.l + (v - x0) / (x1 - x0) * (w - pad.l - pad.r);
  const Y = (v) => h - pad.b - (fy(v) - y0) / (y1 - y0) * (h - pad.t - pad.b);
  axes(ctx, w, h, pad, xAxis ? xAxis.ticks.map(([v, label]) => [X(v), label]) : niceTicks(x0, x1).map((v) => [X(v), fmt(v)]),
       (logY ? logTicks(y0, y1).map((v) => [Y(v), fmt(v)]) : niceTicks(y0, y1).map((v) => [Y(v), fmt(v)])),
       xLabel, yLabel);
  series.forEach((s, i) => {
    const c = s.colour || colour(i);
    const p = [...s.points].sort((a, b) => a.x - b.x);
    if (p.some((q) => q.lo != null)) {
      ctx.fillStyle = c + "30";
      ctx.beginPath();
      p.forEach((q, k) => (k ? ctx.lineTo(X(q.x), Y(q.hi)) : ctx.moveTo(X(q.x), Y(q.hi))));
      [...p].reverse().forEach((q) => ctx.lineTo(X(q.x), Y(q.lo)));
      ctx.closePath();
      ctx.fill();
      // a band of one point has no width: its interval is a whisker
      ctx.strokeStyle = c; ctx.lineWidth = 2;
      if (p.length === 1) p.forEach((q) => { const x = X(q.x); ctx.beginPath(); ctx.moveTo(x, Y(q.lo)); ctx.lineTo(x, Y(q.hi)); ctx.moveTo(x - 5, Y(q.lo)); ctx.lineTo(x + 5, Y(q.lo)); ctx.moveTo(x - 5, Y(q.hi)); ctx.lineTo(x + 5, Y(q.hi)); ctx.stroke(); });
    }
    ctx.strokeStyle = c; ctx.fillStyle = c; ctx.lineWidth = 2;
    ctx.setLineDash(s.dash || []);
    ctx.beginPath();
    p.forEach((q, k) => (k ? ctx.lineTo(X(q.x), Y(q.y)) : ctx.moveTo(X(q.x), Y(q.y))));
    if (s.line !== false) ctx.stroke();
    ctx.setLineDash([]);
    if (s.dots !== false && p.length <= 40) p.forEach((q) => { ctx.beginPath(); ctx.arc(X(q.x), Y(q.y), 3.5, 0, 7); ctx.fill(); if (q.tag) ctx.fillText(q.tag, X(q.x) + 5, Y(q.y) - 5); });
  });
  legend(ctx, w, pad, series.map((s, i) => [s.label, s.colour || colour(i)]));
}

// Ticks of a log axis spanning 10^e0 .. 10^e1: 1-2-5 steps of each decade, thinned to about eight.
function logTicks(e0, e1) {
  const out = [];
  for (let d = Math.floor(e0); d <= Math.ceil(e1); d++) {
    for (const m of [1, 2, 5]) {
      const v = m * Math.pow(10, d), e = Math.log10(v);
      if (e >= e0 - 1e-9 && e <= e1 + 1e-9) out.push(Number(v.toPrecision(6)));
    }
  }
  if (out.length < 3) return niceTicks(Math.pow(10, e0), Math.pow(10, e1)).filter((v) => v > 0);
  const keep = Math.ceil(out.length / 8);
  return out.filter((_, i) => i % keep === 0);
}

function axes(ctx, w, h, pad, xt, yt, xLabel, yLabel) {
  ctx.strokeStyle = "#d0d7de"; ctx.fillStyle = "#57606a"; ctx.lineWidth = 1;
  for (const [y, label] of yt) { ctx.beginPath(); ctx.moveTo(pad.l, y); ctx.lineTo(w - pad.r, y); ctx.stroke(); ctx.fillText(label, pad.l - 8 - ctx.measureText(label).width, y + 4); }
  for (const [x, label] of xt) { ctx.fillText(label, x - ctx.measureText(label).width / 2, h - pad.b + 16); }
  ctx.strokeStyle = "#57606a";
  ctx.beginPath(); ctx.moveTo(pad.l, pad.t); ctx.lineTo(pad.l, h - pad.b); ctx.lineTo(w - pad.r, h - pad.b); ctx.stroke();
  ctx.fillText(xLabel, (pad.l + w - pad.r) / 2 - ctx.measureText(xLabel).width / 2, h - 8);
  ctx.save(); ctx.translate(14, (pad.t + h - pad.b) / 2); ctx.rotate(-Math.PI / 2);
  ctx.fillText(yLabel, -ctx.measureText(yLabel).width / 2, 0); ctx.restore();
}

function legend(ctx, w, pad, items) {
  let x = w - pad.r, y = pad.t + 4;
  ctx.font = "12px system-ui, sans-serif";
  const width = Math.max(...items.map(([l]) => ctx.measureText(l).width)) + 26;
  x -= width;
  const shown = items.slice(0, 24);
  ctx.fillStyle = "rgba(255,255,255,0.85)";
  ctx.fillRect(x - 6, y - 4, width + 4, shown.length * 16 + 6);
  shown.forEach(([label, c], i) => {
    ctx.fillStyle = c; ctx.fillRect(x, y + i * 16 + 2, 14, 8);
    ctx.fillStyle = "#1f2328"; ctx.fillText(label, x + 20, y + i * 16 + 10);
  });
  if (items.length > shown.length) { ctx.fillStyle = "#57606a"; ctx.fillText(`+ ${items.length - shown.length} more`, x + 20, y + shown.length * 16 + 10); }
}

function fmt(v) {
  const a = Math.abs(v);
  if (a >= 10000) return (v / 1000).toFixed(0) + "k";
  if (a >= 1000) return (v / 1000).toFixed(1) + "k";
  if (a === 0) return "0";
  if (a < 0.01) return v.toExponential(0);
  return String(Number(v.toPrecision(3)));
}

// Grouped bars with whiskers: groups [name], series [{label, values: [{estimate, low, high}]}].
function barChart(canvas, { groups, series, title, yLabel }) {
  const { ctx, w, h } = setup(canvas);
  const pad = { l: 64, r: 16, t: 28, b: 44 };
  ctx.fillStyle = "#1f2328"; ctx.font = "bold 13px system-ui, sans-serif"; ctx.fillText(title, pad.l, 18);
  ctx.font = "12px system-ui, sans-serif";
  if (!groups.length || !series.length) { ctx.fillStyle = "#57606a"; ctx.fillText("no evaluation yet", w / 2 - 40, h / 2); return; }
  const Y = (v) => h - pad.b - v * (h - pad.t - pad.b);
  const gw = (w - pad.l - pad.r) / groups.length;
  axes(ctx, w, h, pad, groups.map((g, i) => [pad.l + gw * (i + 0.5), g]), niceTicks(0, 1, 5).map((v) => [Y(v), `${Math.round(100 * v)}%`]), "sub-task", yLabel);
  const bw = Math.min(90, (gw * 0.7) / series.length);
  series.forEach((s, k) => {
    ctx.fillStyle = colour(k); ctx.strokeStyle = "#1f2328";
    s.values.forEach((v, i) => {
      if (!v) return;
      const x = pad.l + gw * i + (gw - bw * series.length) / 2 + k * bw;
      ctx.fillStyle = colour(k);
      ctx.fillRect(x + 1, Y(v.estimate), bw - 2, Y(0) - Y(v.estimate));
      ctx.beginPath(); ctx.moveTo(x + bw / 2, Y(v.low)); ctx.lineTo(x + bw / 2, Y(v.high)); ctx.stroke();
    });
  });
  legend(ctx, w, pad, series.map((s, k) => [s.label, colour(k)]));
}

function sparkline(canvas, points) {
  const { ctx, w, h } = setup(canvas);
  if (points.length < 2) { ctx.fillStyle = "#8c959f"; ctx.fillText(points.length ? "1 point" : "–", 4, h / 2 + 4); return; }
  const ys = points.map((p) => Math.log10(Math.max(p[1], 1e-12)));
  const x0 = points[0][0], x1 = points[points.length - 1][0] || 1;
  const y0 = Math.min(...ys), y1 = Math.max(...ys) || y0 + 1;
  ctx.strokeStyle = "#1f6feb"; ctx.lineWidth = 1.5; ctx.beginPath();
  points.forEach((p, i) => {
    const x = 2 + (p[0] - x0) / ((x1 - x0) || 1) * (w - 4), y = h - 3 - (ys[i] - y0) / ((y1 - y0) || 1) * (h - 6);
    i ? ctx.lineTo(x, y) : ctx.moveTo(x, y);
  });
  ctx.stroke();
}

function profileRows(experiments) {
  // the newest evaluation with trials of each experiment
  return experiments.map((e) => [e, [...e.evaluations].reverse().find((ev) => ev.profile.length)]).filter(([, ev]) => ev);
}

function drawFigures(experiments, curveX) {
  const withCurve = experiments.filter((e) => e.curve.length);
  lineChart($("fig-success"), {
    title: "Success rate", xLabel: "cumulative human frames", yLabel: "success rate", yMin: 0, yMax: 1, xAxis: curveX,
    series: withCurve.map((e) => ({ label: e.name, points: e.curve.map((p) => ({ x: p.human_frames, y: p.success.estimate, lo: p.success.low, hi: p.success.high, tag: `r${p.round_index}` })) })),
  });
  const maxSub = Math.max(1, ...experiments.map((e) => e.subtasks.length));
  lineChart($("fig-progress"), {
    title: "Mean progress", xLabel: "cumulative human frames", yLabel: "sub-tasks completed", yMin: 0, yMax: maxSub, xAxis: curveX,
    series: withCurve.map((e) => ({ label: e.name, points: e.curve.map((p) => ({ x: p.human_frames, y: p.progress.estimate, lo: Math.max(0, p.progress.low), hi: Math.min(maxSub, p.progress.high), tag: `r${p.round_index}` })) })),
  });
  const rows = profileRows(experiments);
  const longest = rows.reduce((a, [, ev]) => (ev.profile.length > a.length ? ev.profile.map((p) => p.name) : a), []);
  barChart($("fig-profile"), {
    title: "Performance profile (newest evaluation per experiment)", yLabel: "trials completing it",
    groups: longest, series: rows.map(([e, ev]) => ({ label: `${e.name} · eval ${ev.id}`, values: longest.map((_, i) => ev.profile[i]) })),
  });
  lineChart($("fig-loss"), {
    title: "Training loss (log scale)", xLabel: "step", yLabel: "loss", logY: true,
    series: experiments.flatMap((e) => e.jobs.filter((j) => j.losses.length).map((j) => ({ label: `${e.name} · job ${j.id}`, points: j.losses.map(([x, y]) => ({ x, y })) }))),
  });
}

// -- studies: the report of `rac study run`, from the database ----------------------------------------
//
// GET /api/v1/studies (small: when each report was written) is asked with every poll while the DB
// holds a study; the picked study's report is fetched and its figures drawn only when its
// updated_at moved (the runner writes it after every finished step). Every figure is drawn from
// report.figures.<name>.data, the numbers the PNGs of report.json are drawn from;
// window.racSupervisor.studyFigures holds what each canvas shows (the tests read it).

const STUDIES_API = "/api/v1/studies";
const study = { list: [], pick: null, shownAt: null, report: null, drawn: {} };
stats.studyFigures = study.drawn;
stats.studyFetches = 0;

async function getJson(url) {
  const response = await fetch(url, { headers: { Authorization: `Bearer ${state.token}` }, cache: "no-store" });
  if (!response.ok) throw new Error(`${url}: ${response.status} ${await message(response)}`);
  return response.json();
}

async function pollStudies() {
  try {
    study.list = await getJson(STUDIES_API);
    pickStudy();
    const row = study.list.find((s) => s.name === study.pick);
    $("study-report").hidden = !study.list.length;
    if (!row) return;
    const beat = row.heartbeat_at ? ` · last heartbeat ${esc(new Date(row.heartbeat_at).toLocaleTimeString())}` : "";
    const shown = { complete: "complete", running: "<b>running</b>", stopped: "<b>stopped</b> (resume it with rac study run --resume)" };
    $("study-state").dataset.state = row.state;
    $("study-state").innerHTML = `${shown[row.state] ?? esc(row.state)} · ${row.rounds_done} / ${row.rounds_total} rounds · written ${esc(new Date(row.updated_at).toLocaleTimeString())}${row.state === "complete" ? "" : beat}`;
    if (row.updated_at === study.shownAt) return;
    const report = await getJson(`${STUDIES_API}/${encodeURIComponent(row.name)}`);
    stats.studyFetches += 1;
    if (row.name !== study.pick) return;  // picked another while it loaded
    Object.assign(study, { report, shownAt: row.updated_at });
    renderStudyReport(report);
  } catch (err) {
    stats.errors += 1;
    $("study-state").textContent = `study report failed: ${err.message}; retrying`;
  }
}

function pickStudy() {
  const names = study.list.map((s) => s.name);
  if (!names.includes(study.pick)) { study.pick = names[0] ?? null; study.shownAt = null; }
  const select = $("study-pick");
  if ([...select.options].map((o) => o.value).join("\n") !== names.join("\n")) {
    select.innerHTML = names.map((n) => `<option value="${esc(n)}">${esc(n)}</option>`).join("");
  }
  select.value = study.pick ?? "";
}

$("study-pick").addEventListener("change", () => {
  Object.assign(study, { pick: $("study-pick").value, shownAt: null });
  pollStudies();
});

function renderStudyReport(report) {
  $("study-findings").innerHTML = `<tr><th>finding</th><th>verdict</th><th>p</th><th>numbers</th></tr>` +
    report.findings.map((f, i) => `<tr data-finding="${i}"><td>${esc(f.finding)}</td><td class="verdict" data-field="verdict">${esc(f.verdict)}</td>
      <td data-field="p">${num(findingP(f), 3)}</td><td data-field="numbers">${esc(findingNumbers(f))}</td></tr>`).join("");
  $("study-rows").innerHTML = `<tr><th>arm</th><th>round</th><th>human frames</th><th>success [95% Wilson]</th><th>progress [95% t]</th>
    <th>sub-task success</th><th>recovery:correction</th><th>interventions</th><th>self-recoveries / rollout</th><th>mean successful length</th></tr>` +
    report.rows.map((r) => `<tr data-study-row="${esc(r.arm)}-${r.round}"><td>${esc(r.arm)}</td><td>${r.round}</td><td data-field="human-frames">${r.human_frames}</td>
      <td data-field="success">${num(r.success)} [${num(r.success_low)}, ${num(r.success_high)}]</td>
      <td data-field="progress">${num(r.progress)} [${num(r.progress_low)}, ${num(r.progress_high)}]</td>
      <td>${r.subtask_success.map((v) => num(v)).join(" / ")}</td><td data-field="ratio">${ratioText(r)}</td><td>${r.interventions}</td>
      <td>${num(r.self_recoveries_per_rollout)}</td><td>${num(r.successful_length_mean, 1)}</td></tr>`).join("");
  drawStudyFigures(report);
}

function findingP(f) {
  return f.p ?? null;  // the p-value the verdict rests on (server.study.report.findings); none: descriptive
}

function findingNumbers(f) {
  const sign = (v, d = 2) => (v == null ? "–" : (v >= 0 ? "+" : "") + Number(v).toFixed(d));
  if (f.comparison) {
    const c = f.comparison;
    return `${c.a} − ${c.b}: success ${sign(c.success_diff)} (p ${num(c.success_p, 3)}), progress ${sign(c.progress_diff)} (p ${num(c.progress_p, 3)}), successful length ${sign(c.successful_length_diff, 1)} (p ${num(c.successful_length_p, 3)})`;
  }
  if (f.fit) return `slope ${num(f.fit.slope)}, r ${num(f.fit.r)} (p ${num(f.fit.p, 3)})`;
  return Object.entries(f.ratios || {}).map(([arm, vs]) => `${arm}: ${vs.map((v) => num(v)).join(", ")}`).join("; ");
}

function ratioText(r) {
  if (!r.recovery_frames && !r.correction_frames) return "–";
  return r.recovery_frames ? `1:${(r.correction_frames / r.recovery_frames).toFixed(2)}` : `0:${r.correction_frames}`;
}

function armColour(report, arm) {
  const i = report.config.arms.indexOf(arm);
  return i < 0 ? "#57606a" : colour(i);
}

function drawStudy(id, kind, spec) {
  study.drawn[id] = spec;
  (kind === "bars" ? barsChart : lineChart)($(id), spec);
}

function drawStudyFigures(report) {
  const fig = (name) => report.figures[name]?.data;
  const c = (arm) => armColour(report, arm);
  const subtasks = report.rows[0]?.subtask_success.length || 3;
  const scaling = fig("scaling") || {};
  const curve = (key, clip) => Object.entries(scaling).map(([arm, s]) => ({ label: arm, colour: c(arm),
    points: s.human_frames.map((x, i) => ({ x, y: s[key][i], lo: clip(s[`${key}_low`][i]), hi: clip(s[`${key}_high`][i]), tag: `r${s.round[i]}` })) }));
  drawStudy("study-scaling-success", "line", { title: "Scaling: success (95% Wilson bands)", xLabel: "cumulative human frames",
    yLabel: "success rate", yMin: 0, yMax: 1, series: curve("success", (v) => v) });
  drawStudy("study-scaling-progress", "line", { title: "Scaling: mean sub-tasks done (95% t bands)", xLabel: "cumulative human frames",
    yLabel: "mean sub-tasks done", yMin: 0, yMax: subtasks, series: curve("progress", (v) => Math.min(subtasks, Math.max(0, v))) });
  const profiles = Object.entries(fig("profiles") || {}).flatMap(([k, arms]) => Object.entries(arms).map(([arm, shares]) => ({
    label: `${arm} · round ${k}`, colour: c(arm), dash: Number(k) ? [] : [4, 3],
    points: shares.map((y, i) => ({ x: i + 1, y, tag: i === shares.length - 1 ? `r${k}` : "" })) })));
  drawStudy("study-profiles", "line", { title: "Performance profiles: share of trials with ≥ k sub-tasks", xLabel: "sub-tasks completed ≥ k",
    yLabel: "share of trials", yMin: 0, yMax: 1, series: profiles });
  const comp = Object.entries(fig("composition") || {}).flatMap(([arm, s]) => s.round.map((k, i) => [`${arm} r${k}`, s.recovery_frames[i], s.correction_frames[i]]));
  drawStudy("study-composition", "bars", { title: "Intervention composition per round", xLabel: "arm, round", yLabel: "human frames", stacked: true,
    groups: comp.map((g) => g[0]), series: [{ label: "recovery", colour: "#d1242f", values: comp.map((g) => g[1]) },
      { label: "correction", colour: "#2da44e", values: comp.map((g) => g[2]) }] });
  drawStudy("study-rule2", "line", { title: "Rule 2 alone against HG-DAgger (95% Wilson)", xLabel: "cumulative human frames",
    yLabel: "success rate", yMin: 0, yMax: 1, series: Object.entries(fig("rule2_ablation") || {}).map(([arm, s]) => ({ label: arm, colour: c(arm),
      points: s.human_frames.map((x, i) => ({ x, y: s.success[i], lo: s.success_low[i], hi: s.success_high[i], tag: `r${s.round[i]}` })) })) });
  drawRecoveries(fig("recoveries_vs_success"), c);
  const lengths = fig("lengths") || { edges: [], arms: {} };
  const bins = lengths.edges.slice(0, -1).map((e, i) => `${fmt(e)}–${fmt(lengths.edges[i + 1])}`);
  drawStudy("study-lengths", "bars", { title: "Rollout lengths at each arm's last round", xLabel: "rollout length (frames)", yLabel: "rollouts",
    groups: bins, series: Object.entries(lengths.arms).flatMap(([arm, h]) => [{ label: `${arm} (all)`, colour: c(arm) + "55", values: h.all },
      { label: `${arm} (successful)`, colour: c(arm), values: h.successful, overlay: true }]) });
}

function drawRecoveries(data, c) {
  const fit = data || { points: [], slope: null };
  const arms = [...new Set(fit.points.map((p) => p.arm))];
  const series = arms.map((arm) => ({ label: arm, colour: c(arm), line: false,
    points: fit.points.filter((p) => p.arm === arm).map((p) => ({ x: p.recoveries, y: p.success, tag: `r${p.round}` })) }));
  let title = "Success against self-recoveries per rollout";
  if (fit.slope != null) {
    const xs = fit.points.map((p) => p.recoveries), x0 = Math.min(...xs), x1 = Math.max(...xs);
    series.push({ label: "fitted line", colour: "#1f2328", dash: [6, 4], dots: false,
      points: [x0, x1].map((x) => ({ x, y: fit.intercept + fit.slope * x })) });
    title += fit.r != null ? ` (r = ${fit.r.toFixed(2)})` : " (r undefined: constant success)";
  } else {
    title += " (too few distinct points for a fit)";
  }
  drawStudy("study-recoveries", "line", { title, xLabel: "self-recoveries per rollout", yLabel: "success rate", yMin: 0, yMax: 1, series });
}

// Bars per group: series [{label, colour, values, overlay}] side by side (overlay: drawn over the
// series before it, in its slot), or stacked.
function barsChart(canvas, { groups, series, title, xLabel, yLabel, stacked }) {
  const { ctx, w, h } = setup(canvas);
  const pad = { l: 64, r: 16, t: 28, b: 44 };
  ctx.fillStyle = "#1f2328"; ctx.font = "bold 13px system-ui, sans-serif"; ctx.fillText(title, pad.l, 18);
  ctx.font = "12px system-ui, sans-serif";
  if (!groups.length || !series.length) { ctx.fillStyle = "#57606a"; ctx.fillText("no data yet", w / 2 - 30, h / 2); return; }
  let slots = 0;
  const slotOf = series.map((s, k) => (stacked ? 0 : s.overlay && k ? slots - 1 : slots++));
  slots = Math.max(1, slots);
  const tops = groups.map((_, i) => (stacked ? series.reduce((a, s) => a + (s.values[i] || 0), 0) : Math.max(...series.map((s) => s.values[i] || 0))));
  const y1 = Math.max(...tops) > 0 ? Math.max(...tops) * 1.05 : 1;
  const Y = (v) => h - pad.b - v / y1 * (h - pad.t - pad.b);
  const gw = (w - pad.l - pad.r) / groups.length;
  const every = Math.max(1, Math.ceil(groups.length * 70 / (w - pad.l - pad.r)));
  axes(ctx, w, h, pad, groups.map((g, i) => [pad.l + gw * (i + 0.5), i % every ? "" : g]), niceTicks(0, y1, 5).map((v) => [Y(v), fmt(v)]), xLabel, yLabel);
  const bw = Math.min(60, (gw * 0.8) / slots);
  const base = groups.map(() => 0);
  series.forEach((s, k) => {
    ctx.fillStyle = s.colour || colour(k);
    s.values.forEach((v, i) => {
      if (!v) return;
      const x = pad.l + gw * i + (gw - bw * slots) / 2 + slotOf[k] * bw, b = stacked ? base[i] : 0;
      ctx.fillRect(x + 1, Y(b + v), bw - 2, Y(b) - Y(b + v));
      if (stacked) base[i] += v;
    });
  });
  legend(ctx, w, pad, series.map((s, k) => [s.label, s.colour || colour(k)]));
}

// -- downloads ---------------------------------------------------------------------------------------

function csvText(rows) {
  const cell = (v) => { const s = v == null ? "" : String(v); return /[",\n]/.test(s) ? `"${s.replace(/"/g, '""')}"` : s; };
  return rows.map((r) => r.map(cell).join(",")).join("\n") + "\n";
}

const CSV = {
  stations: (d) => [["id", "name", "live", "operator", "phase", "clutch", "episode_id", "elapsed_s", "interventions", "late_p99_ms", "late_ticks_1min", "dropped_ticks_1min", "stall_ticks_1min", "camera_hz", "checkpoint", "trouble"],
    ...d.stations.map((s) => [s.id, s.name, s.live, s.operator, s.phase, s.clutch, s.episode_id, s.elapsed_s.toFixed(1), s.interventions, s.window?.late_p99_ms?.toFixed(2), s.window?.late_ticks, s.window?.dropped_ticks, s.window?.stall_ticks, s.window?.camera_hz.toFixed(2), s.checkpoint, s.trouble.join("; ")])],
  scaling: (d) => [["experiment", "round", "human_frames", "trials", "success", "success_low", "success_high", "progress", "progress_low", "progress_high"],
    ...d.experiments.flatMap((e) => e.curve.map((p) => [e.name, p.round_index, p.human_frames, p.trials, p.success.estimate, p.success.low, p.success.high, p.progress.estimate, p.progress.low, p.progress.high]))],
  profile: (d) => [["experiment", "evaluation", "subtask", "share", "low", "high"],
    ...profileRows(d.experiments).flatMap(([e, ev]) => ev.profile.map((p) => [e.name, ev.id, p.name, p.estimate, p.low, p.high]))],
  losses: (d) => [["experiment", "job", "step", "loss"], ...d.experiments.flatMap((e) => e.jobs.flatMap((j) => j.losses.map(([s, l]) => [e.name, j.id, s, l])))],
  rounds: (d) => [["experiment", "round", "status", "budget", "charged", "overspend", "success", "failure", "aborted", "incomplete", "recording", "excluded", "demo_frames", "recovery_frames", "correction_frames"],
    ...d.experiments.flatMap((e) => e.rounds.map((r) => [e.name, r.index, r.status, r.budget, r.charged, r.overspend, r.episodes.success, r.episodes.failure, r.episodes.aborted, r.episodes.incomplete, r.episodes.recording, r.episodes.excluded, r.composition.demo, r.composition.recovery, r.composition.correction]))],
  jobs: (d) => [["experiment", "job", "round", "status", "step", "loss", "error"], ...d.experiments.flatMap((e) => e.jobs.map((j) => [e.name, j.id, j.round_index, j.status, j.step, j.loss, j.error]))],
  study_rows: () => [["arm", "round", "human_frames", "trials", "success", "success_low", "success_high", "progress", "progress_low", "progress_high", "subtask_success", "recovery_frames", "correction_frames", "interventions", "self_recoveries_per_rollout", "successful_length_mean"],
    ...(study.report?.rows || []).map((r) => [r.arm, r.round, r.human_frames, r.trials, r.success, r.success_low, r.success_high, r.progress, r.progress_low, r.progress_high, r.subtask_success.join(" / "), r.recovery_frames, r.correction_frames, r.interventions, r.self_recoveries_per_rollout, r.successful_length_mean])],
  study_findings: () => [["finding", "verdict", "p", "numbers"], ...(study.report?.findings || []).map((f) => [f.finding, f.verdict, findingP(f), findingNumbers(f)])],
  evaluations: (d) => [["experiment", "evaluation", "round", "status", "trials", "success", "success_low", "success_high", "progress", "progress_low", "progress_high", "self_recoveries_mean"],
    ...d.experiments.flatMap((e) => e.evaluations.map((v) => [e.name, v.id, v.round_index, v.status, v.trials, v.success?.estimate, v.success?.low, v.success?.high, v.progress?.estimate, v.progress?.low, v.progress?.high, v.recoveries_mean]))],
};

function save(blob, name) {
  const a = document.createElement("a");
  a.href = URL.createObjectURL(blob);
  a.download = name;
  document.body.appendChild(a);
  a.click();
  setTimeout(() => { URL.revokeObjectURL(a.href); a.remove(); }, 1000);
}

document.addEventListener("click", (e) => {
  const b = e.target.closest("button[data-png], button[data-csv]");
  if (!b || !state.data) return;
  if (b.dataset.png) $(b.dataset.png).toBlob((blob) => save(blob, `${b.dataset.png.replace("fig-", "")}.png`), "image/png");
  else save(new Blob([csvText(CSV[b.dataset.csv](state.data))], { type: "text/csv" }), `${b.dataset.csv}.csv`);
});

window.addEventListener("resize", () => {
  if (state.data) drawFigures(state.data.experiments, state.data.curve_x);
  if (study.report) drawStudyFigures(study.report);
});

state.token = takeToken();
poll();
