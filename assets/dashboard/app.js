// The hexgait dashboard: polls the JSON API of the server that sent this page (see
// src/dashboard.rs) and redraws the curves, the counters and the newest evaluation plan.
"use strict";

const params = new URLSearchParams(location.search);
const token = params.get("token");
const POLL_MS = 2000;
const COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2"];

const state = {
  live: false,
  runs: [],          // [{name, live, checkpoint}]
  selected: [],      // names, in the order shown
  data: {},          // name -> {next, rows, evals}
  charts: {},        // id -> {plot, key}
  planKey: null,
  actorPrev: {},     // id -> [time ms, transitions]
};

async function api(path, query) {
  const q = new URLSearchParams(query || {});
  if (token) q.set("token", token);
  const r = await fetch("api/" + path + "?" + q.toString(), { cache: "no-store" });
  let body;
  try { body = await r.json(); } catch (e) { body = { error: r.statusText }; }
  if (!r.ok) { throw new Error(body.error || r.statusText); }
  return body;
}

function say(msg) { document.getElementById("message").textContent = msg || ""; }

// ---- runs ------------------------------------------------------------------------------------

async function refreshRuns() {
  const r = await api("runs");
  state.live = r.live;
  state.runs = r.runs;
  document.getElementById("mode").textContent = r.live ? "live run" : r.runs.length + " runs";
  if (state.selected.length === 0 && r.runs.length > 0) { state.selected = [r.runs[0].name]; }
  state.selected = state.selected.filter((n) => r.runs.some((x) => x.name === n));
  const box = document.getElementById("runs");
  const names = r.runs.map((x) => x.name).join("\n");
  if (box.dataset.names === names) { return; }
  box.dataset.names = names;
  box.textContent = "";
  r.runs.forEach((run) => {
    const label = document.createElement("label");
    const cb = document.createElement("input");
    cb.type = "checkbox";
    cb.checked = state.selected.includes(run.name);
    cb.disabled = r.live;
    cb.addEventListener("change", () => {
      if (cb.checked) { state.selected.push(run.name); }
      else { state.selected = state.selected.filter((n) => n !== run.name); }
      pollOnce();
    });
    const c = run.checkpoint || {};
    const f = c.field || {};
    const what = c.method ? ` (${c.method}, ${f.env}/${f.piles}, seed ${c.seed})` : "";
    label.append(cb, " " + run.name + what);
    box.append(label);
  });
}

async function refreshData(name) {
  const d = state.data[name] || (state.data[name] = { next: 0, rows: [], evals: [] });
  for (;;) {
    const r = await api("scalars", { run: name, from: d.next });
    // A resume rewrote the file: start again.
    if (r.reset) { d.rows = []; }
    for (const row of r.records) {
      if (!row) { continue; }
      // Update counts only grow; a line at or below the last one replaces what followed it.
      while (d.rows.length && d.rows[d.rows.length - 1].updates >= row.updates) { d.rows.pop(); }
      d.rows.push(row);
    }
    d.next = r.next;
    if (!r.more) { break; }
  }
  d.evals = (await api("evals", { run: name })).records;
}

// ---- charts ----------------------------------------------------------------------------------

const minutes = (row) => row.secs / 60;

function rates(rows, field) {
  const k = 10;
  const out = [];
  for (let i = k; i < rows.length; i++) {
    const dt = rows[i].secs - rows[i - k].secs;
    if (dt > 0) { out.push([minutes(rows[i]), (rows[i][field] - rows[i - k][field]) / dt]); }
  }
  return out;
}

const scalar = (field) => (d) => d.rows.map((r) => [minutes(r), r[field]]);
const evalOf = (field) => (d) => d.evals.map((r) => [r.secs / 60, r[field]]);

const CHARTS = [
  { id: "chart-asr", title: "ASR (train: last 200 episodes; eval: fixed pairs)", range: [0, 1], series: [
    ["train ASR", scalar("train_asr")], ["eval ASR", evalOf("asr"), true]] },
  { id: "chart-aer", title: "AER (reward per step)", series: [
    ["train AER", scalar("train_aer")], ["eval AER", evalOf("aer"), true]] },
  { id: "chart-aes", title: "AES (steps per mm)", series: [
    ["train AES", scalar("train_aes")], ["eval AES", evalOf("aes"), true]] },
  { id: "chart-rates", title: "rates [1/s]", series: [
    ["updates/s", (d) => rates(d.rows, "updates")], ["transitions/s", (d) => rates(d.rows, "transitions")]] },
  { id: "chart-alpha", title: "temperatures", series: [
    ["alpha_d", scalar("alpha_discrete")], ["alpha_c", scalar("alpha_continuous")]] },
  { id: "chart-loss", title: "losses", series: [
    ["J_Q (critic)", scalar("critic_loss")], ["J_pi (policy)", scalar("policy_loss")]] },
  { id: "chart-entropy", title: "entropies", series: [
    ["discrete", scalar("entropy_discrete")], ["continuous", scalar("entropy_continuous")]] },
  { id: "chart-q", title: "mean Q of the actions taken", series: [["Q", scalar("q_mean")]] },
];

function drawChart(def) {
  const el = document.getElementById(def.id);
  const tables = [];
  const series = [{ label: "minutes" }];
  let points = 0;
  let colour = 0;
  state.selected.forEach((name) => {
    const d = state.data[name];
    def.series.forEach(([label, get, dots]) => {
      const pts = d ? get(d) : [];
      points += pts.length;
      tables.push([pts.map((p) => p[0]), pts.map((p) => p[1])]);
      const stroke = COLORS[colour++ % COLORS.length];
      series.push({
        label: state.selected.length > 1 ? name + ": " + label : label,
        stroke,
        width: dots ? 0 : 1.5,
        points: dots ? { show: true, size: 7, fill: stroke } : { show: false },
        spanGaps: true,
      });
    });
  });
  el.dataset.points = String(points);
  if (points === 0) { return; }
  const data = tables.length === 1 ? tables[0] : uPlot.join(tables);
  const key = series.map((s) => s.label).join("|");
  const c = state.charts[def.id];
  if (c && c.key === key) { c.plot.setData(data); return; }
  if (c) { c.plot.destroy(); }
  const plot = new uPlot({
    title: def.title, width: 600, height: 240, series,
    scales: def.range ? { x: { time: false }, y: { range: def.range } } : { x: { time: false } },
    axes: [{ label: "training minutes" }, {}],
  }, data, el);
  state.charts[def.id] = { plot, key };
}

// ---- status ----------------------------------------------------------------------------------

function set(id, text) { document.getElementById(id).textContent = text; }
const fmt = (v, digits) => (typeof v === "number" ? v.toFixed(digits) : "-");
const pct = (v) => (typeof v === "number" ? (100 * v).toFixed(0) + "%" : "-");

function showStatus(st, name) {
  const live = st.live;
  const d = state.data[name];
  const last = d && d.rows.length ? d.rows[d.rows.length - 1] : null;
  const counters = (st.checkpoint && st.checkpoint.counters) || {};
  const s = live || {
    updates: last ? last.updates : counters.updates,
    transitions: last ? last.transitions : counters.transitions,
    episodes: last ? last.episodes : counters.episodes,
    train_asr: last ? last.train_asr : undefined,
    alpha_discrete: last ? last.alpha_discrete : undefined,
    alpha_continuous: last ? last.alpha_continuous : undefined,
  };
  set("st-updates", s.updates ?? "-");
  set("st-updates-per-sec", fmt(s.updates_per_sec, 1));
  set("st-transitions", s.transitions ?? "-");
  set("st-transitions-per-sec", fmt(s.transitions_per_sec, 0));
  set("st-episodes", s.episodes ?? "-");
  set("st-train-asr", pct(s.train_asr));
  set("st-replay", s.replay_size !== undefined
    ? `${s.replay_size} / ${s.replay_capacity} (${pct(s.replay_size / Math.max(1, s.replay_capacity))})` : "-");
  set("st-policy", s.policy_version !== undefined ? `v${s.policy_version} (lag ${s.policy_lag})` : "-");
  set("st-alpha", `${fmt(s.alpha_discrete, 4)} / ${fmt(s.alpha_continuous, 4)}`);
  set("st-workers", s.tfm_workers ? `${s.tfm_workers.alive} / ${s.tfm_workers.total} alive` : "-");
  const ev = d && d.evals.length ? d.evals[d.evals.length - 1] : null;
  set("st-eval", ev ? `ASR ${pct(ev.asr)}, AER ${fmt(ev.aer, 3)}, AES ${fmt(ev.aes, 3)} on ${ev.pairs} pairs at ${ev.updates} updates${ev.best ? " (best so far)" : ""}` : "none yet");
  const body = document.querySelector("#actors tbody");
  body.textContent = "";
  const now = Date.now();
  (s.actors || []).forEach((a) => {
    const prev = state.actorPrev[a.id];
    const rate = prev && now > prev[0] ? (1000 * (a.transitions - prev[1])) / (now - prev[0]) : undefined;
    if (!prev || now - prev[0] >= 1000) { state.actorPrev[a.id] = [now, a.transitions]; }
    const tr = document.createElement("tr");
    [a.id, a.transitions, fmt(rate, 0), "v" + a.policy_version, a.policy_lag,
      fmt(a.seconds_since_batch, 1) + " s ago", a.connected ? "open" : "closed"].forEach((v) => {
      const td = document.createElement("td");
      td.textContent = String(v);
      tr.append(td);
    });
    body.append(tr);
  });
  const wbody = document.querySelector("#workers tbody");
  wbody.textContent = "";
  ((s.tfm_workers && s.tfm_workers.workers) || []).forEach((w) => {
    const tr = document.createElement("tr");
    [w.id, w.alive ? "alive" : "dead", w.transitions, fmt(w.transitions_per_sec, 0), w.refused,
      w.restarts].forEach((v) => {
      const td = document.createElement("td");
      td.textContent = String(v);
      tr.append(td);
    });
    wbody.append(tr);
  });
}

// ---- plan (Fig. 4b: footholds, COM path, body outlines) ----------------------------------------

function drawPlan(p) {
  const canvas = document.getElementById("plan");
  const g = canvas.getContext("2d");
  const W = canvas.width;
  const m = 10;
  const k = (W - 2 * m) / p.field_size;
  const X = (x) => m + x * k;
  const Y = (y) => W - m - y * k;
  g.clearRect(0, 0, W, W);
  const zs = p.piles.map((q) => q[2]);
  const zmin = Math.min(...zs);
  const zmax = Math.max(...zs);
  p.piles.forEach(([x, y, z]) => {
    const t = zmax > zmin ? (z - zmin) / (zmax - zmin) : 0;
    g.fillStyle = `rgb(${Math.round(200 - 120 * t)}, ${Math.round(200 - 120 * t)}, ${Math.round(210 - 60 * t)})`;
    g.beginPath(); g.arc(X(x), Y(y), 3.5, 0, 2 * Math.PI); g.fill();
  });
  g.strokeStyle = "#d62728"; g.lineWidth = 2;
  g.beginPath(); g.arc(X(p.target[0]), Y(p.target[1]), p.target_radius * k, 0, 2 * Math.PI); g.stroke();
  g.strokeStyle = "rgba(31, 119, 180, 0.5)"; g.lineWidth = 1;
  p.stances.forEach((s) => {
    g.beginPath();
    s.outline.forEach(([x, y], i) => (i ? g.lineTo(X(x), Y(y)) : g.moveTo(X(x), Y(y))));
    g.stroke();
  });
  g.fillStyle = "#d62728";
  p.stances.forEach((s) => s.feet.forEach(([x, y]) => { g.beginPath(); g.arc(X(x), Y(y), 2.5, 0, 2 * Math.PI); g.fill(); }));
  g.strokeStyle = "#2ca02c"; g.lineWidth = 2;
  g.beginPath();
  p.stances.forEach((s, i) => (i ? g.lineTo(X(s.com[0]), Y(s.com[1])) : g.moveTo(X(s.com[0]), Y(s.com[1]))));
  g.stroke();
  canvas.dataset.stances = String(p.stances.length);
  set("plan-caption", `${p.stances.length - 1} steps, ${p.success ? "reached the target" : "did not reach the target"}; policy after ${p.updates} updates (${fmt(p.secs / 60, 1)} min)`);
}

// ---- loop ------------------------------------------------------------------------------------

async function poll() {
  try {
    await refreshRuns();
    for (const name of state.selected) { await refreshData(name); }
    CHARTS.forEach(drawChart);
    const first = state.selected[0];
    if (first) {
      showStatus(await api("status", { run: first }), first);
      try {
        const p = await api("plan", { run: first });
        const key = first + "@" + p.updates;
        if (key !== state.planKey) { state.planKey = key; drawPlan(p); }
      } catch (e) { set("plan-caption", e.message); }
    }
    document.body.dataset.polls = String(Number(document.body.dataset.polls || 0) + 1);
    say("");
  } catch (e) {
    say(e.message);
  }
}

// One poll at a time: a click while one runs waits for it.
let running = Promise.resolve();
function pollOnce() {
  running = running.then(poll);
  return running;
}

async function loop() {
  await pollOnce();
  setTimeout(loop, POLL_MS);
}

loop();
