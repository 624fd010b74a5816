// edge-emu dashboard: renders the snapshots that /events streams (Server-Sent Events).
// Everything shown comes from the wire, so it goes into the page as text, never as HTML.
"use strict";

const $ = (id) => document.getElementById(id);
const num = (x, d = 1) => (x === null || x === undefined ? "-" : Number(x).toFixed(d));
const pct = (x) => (x === null || x === undefined ? "-" : (100 * x).toFixed(1) + " %");
const yes = (b) => (b ? "yes" : "no");

function setText(id, text, cls) {
  const el = $(id);
  el.textContent = text;
  if (cls !== undefined) el.className = cls;
}

function fillRows(tableId, rows) {
  const body = $(tableId).tBodies[0];
  while (body.rows.length > rows.length) body.deleteRow(-1);
  rows.forEach((cells, i) => {
    const tr = body.rows[i] || body.insertRow();
    while (tr.cells.length < cells.length) tr.insertCell();
    cells.forEach((c, j) => {
      const cell = typeof c === "object" && c !== null ? c : { text: c };
      tr.cells[j].textContent = cell.text === null || cell.text === undefined ? "-" : String(cell.text);
      tr.cells[j].className = cell.cls || "";
    });
  });
}

// -- charts (uPlot, bundled) ----------------------------------------------------------------------
let accChart = null;
let switches = [];
let snrChart = null;
let snrSeries = 0;

// the time axis spans at least a minute (a first point alone would stretch it over years)
const X_SCALE = { time: true, range: (u, min, max) => (min === null ? [0, 60] : [Math.min(min, max - 60), max]) };

function width(id) {
  return Math.max(300, $(id).clientWidth || 600);
}

function drawSwitches(u) {
  const ctx = u.ctx;
  ctx.save();
  ctx.strokeStyle = "#c8372d";
  ctx.fillStyle = "#c8372d";
  ctx.setLineDash([6, 4]);
  ctx.lineWidth = 1.5 * devicePixelRatio;
  ctx.font = `${12 * devicePixelRatio}px sans-serif`;
  for (const s of switches) {
    const x = u.valToPos(s.t, "x", true);
    if (x < u.bbox.left || x > u.bbox.left + u.bbox.width) continue;
    ctx.beginPath();
    ctx.moveTo(x, u.bbox.top);
    ctx.lineTo(x, u.bbox.top + u.bbox.height);
    ctx.stroke();
    ctx.fillText(`v${s.version}`, x + 4 * devicePixelRatio, u.bbox.top + 14 * devicePixelRatio);
  }
  ctx.restore();
}

function renderAccuracy(acc) {
  switches = acc.switches;
  const s = acc.series;
  const data = [s.t, s.accuracy.map((a) => (a === null ? null : 100 * a))];
  if (accChart === null) {
    accChart = new uPlot({
      width: width("acc-chart"), height: 240,
      scales: { x: X_SCALE, y: { range: [0, 100] } },
      series: [{}, { label: `accuracy, last ${acc.window} labeled frames (%)`, stroke: "#2f7de1", width: 2, spanGaps: true }],
      axes: [{}, { label: "%" }],
      hooks: { draw: [drawSwitches] },
    }, data, $("acc-chart"));
  } else {
    accChart.setData(data);
  }
  setText("switches", switches.length
    ? "version switches: " + switches.map((w) => `v${w.version} from frame ${w.frame} at ${new Date(w.t * 1000).toLocaleTimeString()}`).join(", ")
    : "no version switch seen yet");
}

const COLORS = ["#2f7de1", "#e1762f", "#1a8a3a", "#9b3fd1", "#c8372d", "#6d7684", "#d1a93f", "#3fc1d1"];

function renderSnr(snr, devices) {
  const k = snr.estimated.length;
  if (k === 0) return;
  const setOf = (i) => { const d = devices.find((x) => x.id === i); return d ? d.snr_set : null; };
  const data = [snr.t];
  for (let i = 0; i < k; i++) data.push(snr.estimated[i]);
  for (let i = 0; i < k; i++) data.push(snr.t.map(() => setOf(i)));
  if (snrChart === null || snrSeries !== k) {
    if (snrChart !== null) snrChart.destroy();
    const series = [{}];
    for (let i = 0; i < k; i++) series.push({ label: `device ${i} estimated`, stroke: COLORS[i % COLORS.length], width: 2, spanGaps: true });
    for (let i = 0; i < k; i++) series.push({ label: `device ${i} set`, stroke: COLORS[i % COLORS.length], dash: [4, 4], width: 1 });
    snrChart = new uPlot({ width: width("snr-chart"), height: 220, series, scales: { x: X_SCALE }, axes: [{}, { label: "dB" }] }, data, $("snr-chart"));
    snrSeries = k;
  } else {
    snrChart.setData(data);
  }
}

// -- tables and cards ---------------------------------------------------------------------------
function render(s) {
  setText("system", s.system);
  setText("updated", new Date(s.t * 1000).toLocaleTimeString());
  const sv = s.server;
  setText("frames", sv.frames);
  setText("fps", num(sv.fps));
  setText("incomplete", sv.incomplete);
  setText("version", sv.version === null || sv.version === undefined ? "-" : `v${sv.version}`);
  setText("window", s.accuracy.window);
  setText("accuracy", pct(s.accuracy.current));
  setText("server-alive", yes(sv.alive), sv.alive ? "ok" : "bad");
  const L = sv.latency_ms;
  fillRows("latency", [
    ["end to end (capture to decision)", num(L.end_to_end.p50), num(L.end_to_end.p99)],
    ["transport (send to receive)", num(L.transport.p50), num(L.transport.p99)],
    ["device encode + server align/decode", num(L.device_and_server.p50), num(L.device_and_server.p99)],
  ]);

  const a = s.adapter;
  setText("adapter-label", a.label, a.state === "failed" ? "big bad" : a.state === "committed" ? "big ok" : "big");
  let frac = 0;
  if (a.state === "collecting" && a.adapt_after) frac = Math.min(1, (a.samples || 0) / a.adapt_after);
  else if (a.state === "training" && a.progress !== null) frac = a.progress;
  else if (a.state === "committed" || a.state === "rolling_out" || a.state === "committing") frac = 1;
  $("adapter-bar").style.width = `${(100 * frac).toFixed(0)}%`;
  setText("adapter-alive", yes(a.alive), a.alive ? "ok" : "bad");
  setText("adapter-version", `v${a.version}`);
  setText("adapter-error", a.error || "-");
  fillRows("rounds", a.rounds.map((r) => [
    r.number, r.version === null ? "-" : `v${r.version}`,
    { text: r.outcome, cls: r.outcome === "committed" ? "ok" : r.outcome === "running" ? "" : "bad" },
    r.states.map((x) => x.state).join(" > "), r.switch_frame, num(r.redeploy_seconds, 2), r.error,
  ]));

  fillRows("devices", s.devices.map((d) => [
    d.id, { text: yes(d.alive), cls: d.alive ? "ok" : "bad" }, d.state,
    d.version === null || d.version === undefined ? "-" : `v${d.version}`, d.frames_sent,
    num(d.snr_set), num(d.snr_est), d.restarts,
  ]));

  const rj = s.rejected;
  setText("rejected-total", rj.total, rj.total ? "bad" : "");
  fillRows("rejected", Object.entries(rj.by_reason).map(([k, v]) => [k, v]));
  setText("rejected-by", Object.entries(rj.by_process)
    .map(([p, c]) => `${p}: ` + Object.entries(c).map(([k, v]) => `${k} ${v}`).join(", ")).join("; "));

  renderAccuracy(s.accuracy);
  renderSnr(s.snr, s.devices);
}

// -- the stream -----------------------------------------------------------------------------------
function connect() {
  const es = new EventSource("/events");
  es.onopen = () => setText("conn", "live", "ok");
  es.onerror = () => setText("conn", "reconnecting", "bad");
  es.onmessage = (ev) => {
    try {
      render(JSON.parse(ev.data));
    } catch (err) {
      setText("conn", `bad update: ${err}`, "bad");
    }
  };
}

window.addEventListener("resize", () => {
  if (accChart) accChart.setSize({ width: width("acc-chart"), height: 240 });
  if (snrChart) snrChart.setSize({ width: width("snr-chart"), height: 220 });
});
connect();
