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
    drawFigures(data.experiments);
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

// A line chart: series [{label, colour, points: [{x, y, lo, hi}]}]; bands where lo/hi are given.
function lineChart(canvas, { series, title, xLabel, yLabel, yMin, yMax, logY }) {
  const { ctx, w, h } = setup(canvas);
  const pad = { l: 64, r: 16, t: 28, b: 44 };
  const pts = series.flatMap((s) => s.points);
  ctx.fillStyle = "#1f2328";
  ctx.font = "bold 13px system-ui, sans-serif";
  ctx.fillText(title, pad.l, 18);
  ctx.font = "12px system-ui, sans-serif";
  if (!pts.length) { ctx.fillStyle = "#57606a"; ctx.fillText("no data yet", w / 2 - 30, h / 2); return; }
  const fy = logY ? (v) => Math.log10(Math.max(v, 1e-12)) : (v) => v;
  let x0 = Math.min(...pts.map((p) => p.x)), x1 = Math.max(...pts.map((p) => p.x));
  if (x1 === x0) { x0 -= 1; x1 += 1; }
  let y0 = yMin ?? Math.min(...pts.map((p) => fy(p.lo ?? p.y))), y1 = yMax ?? Math.max(...pts.map((p) => fy(p.hi ?? p.y)));
  if (y1 === y0) { y0 -= 0.5; y1 += 0.5; }
  const X = (v) => pad.l + (v - x0) / (x1 - x0) * (w - pad.l - pad.r);
  const Y = (v) => h - pad.b - (fy(v) - y0) / (y1 - y0) * (h - pad.t - pad.b);
  axes(ctx, w, h, pad, niceTicks(x0, x1).map((v) => [X(v), fmt(v)]),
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
    }
    ctx.strokeStyle = c; ctx.fillStyle = c; ctx.lineWidth = 2;
    ctx.beginPath();
    p.forEach((q, k) => (k ? ctx.lineTo(X(q.x), Y(q.y)) : ctx.moveTo(X(q.x), Y(q.y))));
    ctx.stroke();
    if (p.length <= 40) p.forEach((q) => { ctx.beginPath(); ctx.arc(X(q.x), Y(q.y), 3.5, 0, 7); ctx.fill(); if (q.tag) ctx.fillText(q.tag, X(q.x) + 5, Y(q.y) - 5); });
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

function drawFigures(experiments) {
  const withCurve = experiments.filter((e) => e.curve.length);
  lineChart($("fig-success"), {
    title: "Success rate", xLabel: "cumulative human frames", yLabel: "success rate", yMin: 0, yMax: 1,
    series: withCurve.map((e) => ({ label: e.name, points: e.curve.map((p) => ({ x: p.human_frames, y: p.success.estimate, lo: p.success.low, hi: p.success.high, tag: `r${p.round_index}` })) })),
  });
  const maxSub = Math.max(1, ...experiments.map((e) => e.subtasks.length));
  lineChart($("fig-progress"), {
    title: "Mean progress", xLabel: "cumulative human frames", yLabel: "sub-tasks completed", yMin: 0, yMax: maxSub,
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

window.addEventListener("resize", () => { if (state.data) drawFigures(state.data.experiments); });

state.token = takeToken();
poll();
