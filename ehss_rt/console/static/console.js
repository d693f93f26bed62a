"use strict";
// ehss-rt live console. Data: the WebSocket /api/ws sends min/max buckets of every cycle,
// stamped with the loop's t_s and cycle; this page keeps up to 60 s of them and, for each
// chart, reduces them again to one min/max pair per pixel column.

const GROUPS = [
  { id: "position", title: "Position [m]", on: true, series: [
    ["reference_m", "reference", "#8a939e", [6, 4]], ["position_m", "position", "#1f6feb"]] },
  { id: "error", title: "Error x − x_ref [m]", on: true, series: [["error_m", "error", "#c62828"]] },
  { id: "command", title: "Valve command [V]", on: true, series: [
    ["u_cmd_v", "u_cmd", "#b4bcc6"], ["u_out_v", "u_out", "#e8710a"],
    ["u_applied_v", "u_applied", "#1a7f37"]] },
  { id: "s", title: "Sliding variable s", on: false, series: [["s", "s", "#8250df"]] },
  { id: "velocity", title: "Velocity estimate [m/s]", on: false, series: [
    ["velocity_est_mps", "velocity_est", "#0a7b83"]] },
  { id: "rho", title: "Disturbance estimate rho_hat", on: false, series: [["rho_hat", "rho_hat", "#9a6700"]] },
  { id: "timing", title: "TET and wake-up latency [µs, log]", on: true, log: true, series: [
    ["tet_us", "TET", "#1f6feb"], ["wake_latency_us", "wake latency", "#e8710a"]] },
  { id: "sensor", title: "Sensor status (0 ok, 1 stale, 2 fault)", on: false, series: [
    ["sensor_status", "sensor", "#6b7683"]] },
];
const MAX_HISTORY_S = 60;

const ehss = window.ehss = {
  rate: 1000, bucketDt: 0.004, t: [], cycle: [], mn: {}, mx: {}, health: {},
  lastCycle: -1, lastT: null, messages: 0, latencies: [], charts: {}, paused: false,
  autoscale: true, frozen: {}, droppedMsgs: 0,
};
const $ = (id) => document.getElementById(id);
const clientId = sessionStorage.getItem("ehss-client") || Math.random().toString(36).slice(2);
sessionStorage.setItem("ehss-client", clientId);
$("token").value = sessionStorage.getItem("ehss-token") || "";
$("token").addEventListener("change", () => sessionStorage.setItem("ehss-token", $("token").value));

function fmt(v, digits = 4) {
  if (v === null || v === undefined) return "–";
  if (typeof v !== "number") return String(v);
  if (v !== 0 && (Math.abs(v) < 1e-3 || Math.abs(v) >= 1e5)) {
    return v.toExponential(digits - 1).replace(/\.?0+e/, "e").replace("e+", "e");
  }
  return Number(v.toPrecision(digits)).toString();
}

// ---- charts -------------------------------------------------------------------------
function width() { return Math.max(300, $("plots").clientWidth - 10); }

function makeChart(g) {
  const box = document.createElement("div");
  box.className = "plot"; box.id = "plot-" + g.id; box.hidden = !g.on;
  const h = document.createElement("h3"); h.textContent = g.title; box.appendChild(h);
  $("plots").appendChild(box);
  const opts = {
    width: width(), height: g.id === "position" ? 200 : 150,
    scales: { x: { time: false }, y: g.log ? { distr: 3 } :
      { range: (u, lo, hi) => yRange(g.id, lo, hi) } },
    series: [{ label: "t", value: (u, v) => v == null ? "–" :
      `${v.toFixed(3)} s · cycle ${Math.round(v * ehss.rate)}` }].concat(g.series.map(
      ([ch, label, color, dash]) => ({ label, stroke: color, width: 1.25, dash,
        value: (u, v) => fmt(v), spanGaps: false }))),
    axes: [{ size: 36, label: "t [s] (loop time)", labelSize: 14, labelFont: "11px system-ui" },
      { size: (u, values) => Math.max(48, 22 + 8 * Math.max(0, ...(values || []).map((v) => String(v).length))),
        values: (u, ticks) => g.log ? ticks.map((v) => v == null ? "" : fmt(v, 3)) : tickLabels(ticks),
        splits: g.log ? (u, ai, lo, hi) => [1, 10, 100, 1e3, 1e4, 1e5, 1e6].filter(
          (v) => v >= lo && v <= hi) : undefined }],
    plugins: [markers()],
    cursor: { drag: { x: true, y: false } },
    legend: { live: true },
  };
  const data = [[]].concat(g.series.map(() => []));
  ehss.charts[g.id] = new uPlot(opts, data, box);
}

// Enough decimals to tell neighbouring ticks apart (a settled position moves by micrometres).
function tickLabels(ticks) {
  const vals = ticks.filter((v) => v != null);
  if (vals.length < 2) return ticks.map((v) => v == null ? "" : fmt(v, 3));
  const step = Math.abs(vals[1] - vals[0]) || 1;
  const big = Math.max(...vals.map(Math.abs));
  if (big < 1e-3 || big >= 1e5) return ticks.map((v) => v == null ? "" : fmt(v, 2));
  const dec = Math.max(0, Math.min(9, Math.ceil(-Math.log10(step) - 1e-9)));
  return ticks.map((v) => v == null ? "" : v.toFixed(dec));
}

// A dotted line at every live change (green) and trip (red) from the audit trail.
function markers() {
  return { hooks: { draw: [(u) => {
    const ctx = u.ctx, top = u.bbox.top, h = u.bbox.height;
    ctx.save();
    ctx.setLineDash([3, 3]);
    ctx.lineWidth = 1.5;
    for (const e of ehss.events || []) {
      if ((e.kind === "state" && e.new !== "tripped") || e.kind === "param_refused") continue;
      const x = u.valToPos(Number(e.t_s), "x", true);
      if (!(x >= u.bbox.left && x <= u.bbox.left + u.bbox.width)) continue;
      ctx.strokeStyle = e.kind === "state" ? "#c62828" : "#1a7f37";
      ctx.beginPath(); ctx.moveTo(x, top); ctx.lineTo(x, top + h); ctx.stroke();
    }
    ctx.restore();
  }] } };
}

function yRange(id, lo, hi) {
  if (!ehss.autoscale && ehss.frozen[id]) return ehss.frozen[id];
  if (lo === null || hi === null || !isFinite(lo) || !isFinite(hi)) return [-1, 1];
  if (lo === hi) { const d = Math.abs(lo) * 0.05 || 1e-3; return [lo - d, hi + d]; }
  const pad = (hi - lo) * 0.06;
  return [lo - pad, hi + pad];
}

function lowerBound(arr, x) {
  let lo = 0, hi = arr.length;
  while (lo < hi) { const m = (lo + hi) >> 1; if (arr[m] < x) lo = m + 1; else hi = m; }
  return lo;
}

// One min/max pair per pixel column (or per bucket when there are fewer buckets than columns),
// drawn as two points so a spike of one cycle is never lost.
function columns(g, t0, t1, px) {
  const T = ehss.t, i0 = lowerBound(T, t0), n = T.length - i0;
  const xs = [], ys = g.series.map(() => []);
  if (n <= 0) return [xs].concat(ys);
  const per = Math.max(1, Math.ceil(n / px));
  for (let i = i0; i < T.length; i += per) {
    const j1 = Math.min(T.length, i + per);
    const next = j1 < T.length ? T[j1] : T[j1 - 1] + ehss.bucketDt;
    xs.push(T[i], T[i] + (next - T[i]) / 2);
    g.series.forEach(([ch], s) => {
      const mn = ehss.mn[ch], mx = ehss.mx[ch];
      let a = null, b = null;
      for (let j = i; j < j1; j++) {
        const lo = mn[j], hi = mx[j];
        if (lo !== null && (a === null || lo < a)) a = lo;
        if (hi !== null && (b === null || hi > b)) b = hi;
      }
      if (g.log) { a = a === null ? null : Math.max(1, a); b = b === null ? null : Math.max(1, b); }
      ys[s].push(a, b);
    });
  }
  return [xs].concat(ys);
}

function redraw() {
  if (ehss.paused || ehss.lastT === null) return;
  const hist = Number($("history").value);
  const t1 = ehss.lastT, t0 = t1 - hist;
  for (const g of GROUPS) {
    if (!g.on) continue;
    const u = ehss.charts[g.id];
    u.batch(() => {
      u.setData(columns(g, t0, t1, u.width), false);
      u.setScale("x", { min: Math.max(t0, ehss.t[0] ?? t0), max: t1 });
    });
  }
}

function trim() {
  const keep = ehss.lastT - MAX_HISTORY_S;
  const k = lowerBound(ehss.t, keep);
  if (k > 2000) {
    ehss.t.splice(0, k); ehss.cycle.splice(0, k);
    for (const ch in ehss.mn) { ehss.mn[ch].splice(0, k); ehss.mx[ch].splice(0, k); }
  }
}

// ---- live data ----------------------------------------------------------------------
function connect() {
  // from another host, viewing needs the token too (a browser cannot set headers on a WebSocket)
  const tok = $("token").value.trim();
  const ws = new WebSocket(`ws://${location.host}/api/ws` + (tok ? "?token=" + encodeURIComponent(tok) : ""));
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.type === "hello") {
      ehss.rate = m.rate_hz; ehss.bucketDt = m.bucket / m.rate_hz;
      for (const ch of m.channels) { ehss.mn[ch] = ehss.mn[ch] || []; ehss.mx[ch] = ehss.mx[ch] || []; }
      health(m.health);
      return;
    }
    if (m.type === "dropped") { ehss.droppedMsgs = m.updates; return; }
    if (m.type !== "data") return;
    ehss.messages++;
    for (let i = 0; i < m.t.length; i++) {
      ehss.t.push(m.t[i]); ehss.cycle.push(m.cycle[i]);
      for (const ch in m.mn) { ehss.mn[ch].push(m.mn[ch][i]); ehss.mx[ch].push(m.mx[ch][i]); }
    }
    const h = m.health;
    ehss.lastCycle = h.cycle; ehss.lastT = h.t_s;
    if (h.t0_epoch_ms) {  // real clock: the newest row's age when it reaches the page
      ehss.latencies.push(Date.now() - (h.t0_epoch_ms + h.t_s * 1000));
      if (ehss.latencies.length > 5000) ehss.latencies.splice(0, 1000);
    }
    health(h);
    trim();
  };
  ws.onclose = () => { setState("disconnected"); setTimeout(connect, 1000); };
}

function setState(s) { const b = $("state"); b.textContent = s; b.className = "badge " + s; }

function health(h) {
  ehss.health = h;
  setState(h.state + (h.dry_run ? " (dry run)" : ""));
  $("state").className = "badge " + h.state;
  $("clock").textContent = `t = ${h.t_s == null ? "–" : h.t_s.toFixed(3)} s · cycle ${h.cycle ?? "–"}`;
  const dropped = (h.dropped || 0) + (ehss.droppedMsgs ? ` rows, ${ehss.droppedMsgs} updates` : "");
  const d = $("dropped");
  d.hidden = !(h.dropped || ehss.droppedMsgs);
  d.textContent = `dropped ${dropped}`;
  const lat = ehss.latencies.length ? ehss.latencies[ehss.latencies.length - 1] : null;
  const rows = [
    ["state", h.state], ["trip", h.trip || "none"], ["overruns", h.overruns],
    ["skipped periods", h.skipped], ["TET p99 (last 1 s)", h.tet_p99_us == null ? "–" : h.tet_p99_us.toFixed(1) + " µs"],
    ["sample age", h.sample_age_us == null ? "–" : h.sample_age_us.toFixed(0) + " µs"],
    ["sensor", ["ok", "stale", "fault"][h.sensor_status] ?? "–"],
    ["position", h.position_m == null ? "–" : h.position_m.toFixed(5) + " m"],
    ["clock / rate", `${h.clock} / ${h.rate_hz} Hz`],
    ["display latency", lat == null ? "– (real clock only)" : lat.toFixed(0) + " ms"],
    ["rows seen / dropped", `${h.rows} / ${h.dropped}`],
  ];
  $("health").innerHTML = "";
  for (const [k, v] of rows) {
    const tr = document.createElement("tr");
    const a = document.createElement("td"); a.textContent = k;
    const b = document.createElement("td"); b.textContent = String(v);
    if (k === "trip" && h.trip) b.style.color = "#c62828";
    tr.append(a, b); $("health").appendChild(tr);
  }
}

// ---- API ----------------------------------------------------------------------------
async function api(method, path, body, text = false) {
  const headers = { "X-Console-Client": clientId };
  const tok = $("token").value.trim();
  if (tok) headers.Authorization = "Bearer " + tok;
  if (body !== undefined && !text) headers["Content-Type"] = "application/json";
  const r = await fetch(path, { method, headers, body: body === undefined ? undefined :
    (text ? body : JSON.stringify(body)) });
  let data = null;
  try { data = await r.json(); } catch (e) { data = { error: `HTTP ${r.status}` }; }
  return { ok: r.ok, status: r.status, data };
}

function message(text, ok) { const m = $("message"); m.textContent = text; m.className = "message " + (ok ? "ok" : "err"); }

async function loadParams() {
  const r = await api("GET", "/api/params");
  if (!r.ok) return;
  const body = $("params").querySelector("tbody");
  for (const [name, p] of Object.entries(r.data.params)) {
    let tr = body.querySelector(`tr[data-name="${name}"]`);
    if (!tr) {
      tr = document.createElement("tr"); tr.dataset.name = name;
      const lo = p.min_exclusive ? "(" : "[", tight = p.tighten ? (p.tighten === "down" ? " ↓" : " ↑") : "";
      tr.innerHTML = `<td class="name"></td><td class="live"></td><td><input></td><td class="range"></td>`;
      tr.querySelector(".name").textContent = name.replace(/^controller\./, "");
      tr.querySelector(".name").title = `${name}: ${p.doc}`;
      tr.querySelector(".range").textContent = `${lo}${fmt(p.min)}, ${fmt(p.max)}] ${p.unit}${tight}`;
      if (p.tighten) tr.querySelector(".range").title = "a limit: may only be tightened while live";
      const inp = tr.querySelector("input");
      inp.name = name; inp.inputMode = "decimal";
      inp.addEventListener("input", () => inp.classList.toggle("edited", inp.value.trim() !== ""));
      body.appendChild(tr);
    }
    tr.querySelector(".live").textContent = fmt(p.value, 6);
  }
}

$("apply").onclick = async () => {
  const changes = {};
  for (const inp of $("params").querySelectorAll("input")) {
    const v = inp.value.trim();
    if (v === "") continue;
    const x = Number(v);
    changes[inp.name] = v === "" || isNaN(x) ? v : x;  // a non-number goes as text: the server says why
  }
  if (!Object.keys(changes).length) { message("nothing to apply: type a new value first", false); return; }
  const r = await api("POST", "/api/params", changes);
  if (r.ok) {
    message(`applied at cycle ${r.data.applied_cycle} (t = ${r.data.t_s.toFixed(3)} s): ` +
      Object.entries(r.data.values).map(([k, v]) => `${k.replace(/^controller\./, "")} ${fmt(r.data.old[k], 6)} → ${fmt(v, 6)}`).join(", "), true);
    for (const inp of $("params").querySelectorAll("input")) { inp.value = ""; inp.classList.remove("edited"); }
    loadParams(); loadEvents();
  } else {
    message(`refused (${r.status}): ${r.data.error}`, false);
  }
};
$("revert").onclick = () => { for (const inp of $("params").querySelectorAll("input")) { inp.value = ""; inp.classList.remove("edited"); } message("", true); };

$("stop").onclick = () => { $("stop-confirm").hidden = false; setTimeout(() => { $("stop-confirm").hidden = true; }, 5000); };
$("stop-confirm").onclick = async () => {
  $("stop-confirm").hidden = true;
  const r = await api("POST", "/api/stop", {});
  message(r.ok ? r.data.note : `stop refused (${r.status}): ${r.data.error}`, r.ok);
};

async function loadEvents() {
  const r = await api("GET", "/api/events");
  if (!r.ok) return;
  ehss.events = r.data.events;
  const ol = $("events"); ol.innerHTML = "";
  for (const e of r.data.events.slice().reverse()) {
    const li = document.createElement("li");
    const refused = e.kind === "param_refused" ? "refused " : "";
    li.textContent = `cycle ${e.cycle} · t ${Number(e.t_s).toFixed(3)} s · ${refused}${e.name}: ${fmt(e.old, 6)} → ${fmt(e.new, 6)} `;
    const w = document.createElement("span"); w.className = "who"; w.textContent = `(${e.who})${e.detail || e.reason ? " " + (e.detail || e.reason) : ""}`;
    li.appendChild(w); ol.appendChild(li);
  }
}

// ---- capture and sets ---------------------------------------------------------------
async function loadCapture() {
  const r = await api("GET", "/api/capture");
  if (!r.ok) return;
  const files = r.data.files.map((f) => `${f.path} (trigger at cycle ${f.trigger_cycle}, ${f.rows} rows)`);
  $("cap-status").textContent = `${r.data.state}` + (files.length ? ` · saved: ${files.slice(-3).join("; ")}` : "");
}
$("cap-arm").onclick = async () => {
  const r = await api("POST", "/api/capture", { channel: $("cap-channel").value, level: Number($("cap-level").value),
    edge: $("cap-edge").value, pre_fraction: Number($("cap-pre").value) / 100,
    length_s: Number($("cap-length").value), mode: $("cap-mode").value });
  if (!r.ok) $("cap-status").textContent = `refused (${r.status}): ${r.data.error}`; else loadCapture();
};
$("cap-force").onclick = async () => { const r = await api("POST", "/api/capture/force", {}); if (!r.ok) $("cap-status").textContent = r.data.error; else loadCapture(); };
$("cap-stop").onclick = async () => { await api("POST", "/api/capture/stop", {}); loadCapture(); };

$("set-save").onclick = async () => {
  const r = await api("POST", "/api/sets/save", {});
  $("set-out").textContent = r.ok ? `saved ${r.data.path}` : `refused (${r.status}): ${r.data.error}`;
};
$("set-load").onchange = async (ev) => {
  const f = ev.target.files[0]; if (!f) return;
  const r = await api("POST", "/api/sets/load", await f.text(), true);
  $("set-out").textContent = r.ok ? (r.data.applied_cycle == null ? r.data.note :
    `loaded ${f.name}: applied at cycle ${r.data.applied_cycle}`) : `refused (${r.status}): ${r.data.error}`;
  ev.target.value = ""; loadParams(); loadEvents();
};
async function doDiff() {
  const a = $("diff-a").files[0], b = $("diff-b").files[0];
  if (!a) return;
  const r = await api("POST", "/api/sets/diff", { a: await a.text(), b: b ? await b.text() : "live" });
  $("set-out").textContent = r.ok ? (r.data.diff.length ? r.data.diff.map((d) => `${d.name}${d.live ? "" : " (not live)"}: ${fmt(d.a, 6)} | ${fmt(d.b, 6)}`).join("; ") : "no differences")
    : `diff refused: ${r.data.error}`;
}
$("diff-a").onchange = doDiff; $("diff-b").onchange = doDiff;

// ---- controls -----------------------------------------------------------------------
$("pause").onclick = () => {
  ehss.paused = !ehss.paused;
  $("pause").textContent = ehss.paused ? "Resume" : "Pause";
  if (!ehss.paused) redraw();
};
$("autoscale").onchange = () => {
  ehss.autoscale = $("autoscale").checked;
  for (const g of GROUPS) { const u = ehss.charts[g.id]; ehss.frozen[g.id] = [u.scales.y.min, u.scales.y.max]; }
};
$("history").onchange = () => redraw();
window.addEventListener("resize", () => { for (const g of GROUPS) ehss.charts[g.id].setSize({ width: width(), height: ehss.charts[g.id].height }); });

async function init() {
  for (const g of GROUPS) {
    makeChart(g);
    const l = document.createElement("label");
    l.innerHTML = `<input type="checkbox" ${g.on ? "checked" : ""}> ${g.id}`;
    l.querySelector("input").onchange = (e) => { g.on = e.target.checked; $("plot-" + g.id).hidden = !g.on; redraw(); };
    $("groups").appendChild(l);
  }
  const st = await api("GET", "/api/status");
  if (st.ok) {
    for (const c of st.data.columns) { const o = document.createElement("option"); o.textContent = c; $("cap-channel").appendChild(o); }
    $("cap-channel").value = "position_m";
    $("set-download").download = st.data.recording.split("/").pop().replace(/\.ehrec$/, "") + ".live.toml";
  }
  await loadParams(); loadEvents(); loadCapture();
  connect();
  setInterval(redraw, 100);
  setInterval(() => { loadParams(); loadEvents(); loadCapture(); }, 2000);
}
init();
