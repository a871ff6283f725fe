// The dashboard page: one EventSource on <prefix>/** (the Zenoh REST plugin's events, so the page
// runs against zenohd's REST plugin too: ?zenoh=<its base URL>&prefix=radswarm/<fleet>), events
// coalesced and drawn once per animation frame. Extras of gcs dashboard, each optional:
// GET /scenario.json (the world; without it the view fits the data) and GET /replay.json (a
// replay: the slider reopens the stream at ?t=<s>&speed=<x>).

import {FleetModel} from "./model.js";
import {colorOf, drawBounds, drawStatistic, drawTopView} from "./draw.js";

const params = new URLSearchParams(location.search);
const templated = document.querySelector('meta[name="fleet-prefix"]').content;
const prefix = params.get("prefix") || (templated.startsWith("{{") ? "radswarm/default" : templated);
const base = (params.get("zenoh") || "").replace(/\/+$/, "");
const expr = `${prefix}/**`;
const TABLE_PERIOD_MS = 250; // DOM text (table, numbers, alerts) is refreshed at most this often
const STATS_FRAMES = 1200;

const $ = (id) => document.getElementById(id);
const model = new FleetModel(prefix);
let world = null;
let replay = null; // GET /replay.json's answer, or null when live
let speed = 1;
let paused = false;
let source = null;
let streamError = false;
let pending = []; // kind, data, kind, data, ... since the last frame
let lastEventPerf = performance.now();
let lastTable = -Infinity;
let drawnDetections = -1;
let detections = 0;
const rows = new Map();

// Frame statistics for tests and bench/bench_dashboard_page.py: the work each frame did (ms),
// the frame-to-frame interval (ms) and the events it took.
const stats = {frames: 0, work: [], interval: [], events: 0, last: null};
function record(work, interval, events) {
  stats.frames += 1;
  stats.events += events;
  stats.work.push(work);
  if (interval !== null) stats.interval.push(interval);
  if (stats.work.length > STATS_FRAMES) stats.work.shift();
  if (stats.interval.length > STATS_FRAMES) stats.interval.shift();
}

window.dashboard = {
  model, stats, markers: {}, prefix,
  get replay() { return replay; },
  resetStats() { stats.frames = 0; stats.work.length = 0; stats.interval.length = 0; stats.events = 0; },
};

$("fleet").textContent = expr;

function setStatus(state, text) {
  const el = $("status");
  el.dataset.state = state;
  el.textContent = text;
}

function open(offset) {
  if (source) source.close();
  pending = [];
  let url = `${base}/${expr}`;
  if (replay) {
    model.reset();
    url += `?t=${offset.toFixed(3)}&speed=${speed}`;
  }
  source = new EventSource(url);
  source.onopen = () => {
    streamError = false;
    setStatus("live", replay ? "replay" : "live");
  };
  source.onerror = () => {
    streamError = true;
    setStatus("lost", "stream lost, retrying…");
    if (replay && source.readyState !== EventSource.CLOSED) {
      // EventSource would reconnect to the same ?t= and replay from there: reopen where we are.
      source.close();
      setTimeout(() => { if (!paused) open(position()); }, 2000);
    }
  };
  for (const kind of ["PUT", "DELETE"]) {
    source.addEventListener(kind, (e) => { pending.push(kind, e.data); });
  }
  // An unnamed event (a proxy that drops the event line) is a put.
  source.onmessage = (e) => { pending.push("PUT", e.data); };
}

// Seconds into the recording of the newest event.
function position() {
  if (!replay || model.clock === null) return 0;
  return Math.min(Math.max(model.clock - replay.start, 0), replay.duration);
}

// The data clock: the newest sample's timestamp, run on at the stream's pace since it arrived.
function dataNow(perf) {
  if (model.clock === null) return null;
  if (replay && paused) return model.clock;
  const t = model.clock + ((perf - lastEventPerf) / 1000) * (replay ? speed : 1);
  return replay ? Math.min(t, replay.start + replay.duration) : t;
}

// --------------------------------------------------------------------------- text panels

const fmtP = (p) => (p === null || p === undefined || !Number.isFinite(p)) ? "—"
  : p === 0 ? "0" : p < 0.01 ? p.toExponential(1) : p.toPrecision(2);
const fmtN = (x, d = 2) => (x === null || x === undefined || !Number.isFinite(Number(x))) ? "—" : Number(x).toFixed(d);

function banner(det) {
  const el = $("banner");
  if (!det) return;
  const left = Math.max(det.deadline_s - det.elapsed_s, 0);
  let text, sub;
  switch (det.decision) {
    case "radioactive":
      text = `RADIOACTIVE — PFA ≤ ${fmtP(det.pfa_bound)}`;
      sub = `at ${fmtN(det.decided_at_s, 1)} s, statistic ${fmtN(det.statistic)}: ${det.reason ?? ""}`;
      break;
    case "not_radioactive":
      text = `not radioactive — PMD ≤ ${fmtP(det.pmd_bound)}`;
      sub = `at ${fmtN(det.decided_at_s, 1)} s; PFA ≤ ${fmtP(det.pfa_bound)}: ${det.reason ?? ""}`;
      break;
    case "inconclusive":
      text = `inconclusive — ${det.reason ?? "no guarantee"}`;
      sub = `PMD ≤ ${fmtP(det.pmd_bound)}, PFA ≤ ${fmtP(det.pfa_bound)} at ${fmtN(det.decided_at_s, 1)} s`;
      break;
    default:
      text = `pending — ${left.toFixed(1)} s to the deadline`;
      sub = det.pmd_bound_projected === null || det.pmd_bound_projected === undefined
        ? "no formation: no projected PMD bound"
        : `PMD bound at the deadline if the formation holds: ${fmtP(det.pmd_bound_projected)}`;
  }
  el.dataset.decision = det.decision;
  el.replaceChildren(text, Object.assign(document.createElement("small"), {textContent: sub}));
}

function numbers(det) {
  if (!det) return;
  const left = Math.max(det.deadline_s - det.elapsed_s, 0);
  const refused = Object.entries(det.refused ?? {}).filter(([, n]) => n > 0);
  const items = [
    ["statistic", fmtN(det.statistic, 3)],
    ["threshold J", det.threshold === null ? "none (infeasible)" : fmtN(det.threshold, 3)],
    ["sequential stops", det.early_upper == null ? "off"
      : `${fmtN(det.early_lower, 3)} / ${fmtN(det.early_upper, 3)}`],
    ["PFA bound", fmtP(det.pfa_bound)],
    ["PMD bound", fmtP(det.pmd_bound)],
    ["PMD projected", fmtP(det.pmd_bound_projected)],
    ["to deadline", `${left.toFixed(1)} s of ${fmtN(det.deadline_s, 0)}`],
    ["gaps", String(det.gaps ?? 0)],
    ["refused", refused.length ? refused.map(([k, n]) => `${k} ${n}`).join(", ") : "0"],
    ["data link", det.data_link_up === false ? "DOWN" : "up"],
    ["formation", model.formation ? `${model.formation.status}, ${fmtN(model.formation.solve_ms, 1)} ms` : "—"],
  ];
  $("numbers").replaceChildren(...items.flatMap(([k, v]) => [
    Object.assign(document.createElement("dt"), {textContent: k}),
    Object.assign(document.createElement("dd"), {textContent: v}),
  ]));
}

function alerts(now) {
  const list = model.alerts(now, !streamError);
  const ul = $("alerts");
  if (!list.length) {
    ul.replaceChildren(Object.assign(document.createElement("li"), {className: "none", textContent: "none"}));
    return;
  }
  ul.replaceChildren(...list.map((a) => {
    const li = document.createElement("li");
    li.dataset.kind = a.kind;
    li.textContent = a.text;
    return li;
  }));
}

function cell(row, k, text, bad = false) {
  const c = row.cells[k];
  if (c.textContent !== text) c.textContent = text;
  c.classList.toggle("bad", bad);
}

function table(now) {
  const body = $("vehicles");
  for (const veh of [...model.vehicles.values()].sort((a, b) => a.sysid - b.sysid)) {
    let row = rows.get(veh.sysid);
    if (!row) {
      row = document.createElement("tr");
      row.dataset.sysid = String(veh.sysid);
      for (let i = 0; i < 11; i++) row.insertCell();
      row.cells[0].className = "swatch";
      row.cells[0].style.color = colorOf(veh.sysid);
      row.cells[0].textContent = `■ ${veh.sysid}`;
      const after = [...rows.keys()].filter((s) => s > veh.sysid).sort((a, b) => a - b)[0];
      body.insertBefore(row, after === undefined ? null : rows.get(after));
      rows.set(veh.sysid, row);
    }
    const s = veh.state;
    const [x, y, z] = s.pos_enu ?? [NaN, NaN, NaN];
    const vel = s.vel_enu ?? [0, 0, 0];
    const goal = model.goalOf(veh);
    const age = now !== null && veh.ts !== null ? now - veh.ts : null;
    cell(row, 1, String(s.mode ?? "—"));
    cell(row, 2, s.armed ? "yes" : "no");
    cell(row, 3, s.link_up ? "up" : "LOST", !s.link_up);
    cell(row, 4, fmtN(z, 2));
    cell(row, 5, s.in_formation ? "yes" : "no");
    cell(row, 6, fmtN(s.phi, 3));
    cell(row, 7, fmtN(Math.hypot(vel[0], vel[1], vel[2]), 2));
    cell(row, 8, goal ? fmtN(Math.hypot(goal[0] - x, goal[1] - y, goal[2] - z), 2) : "—");
    const sp = s.setpoint_age_s;
    // Set-points stream at tens of hertz while the station flies the vehicle: half a second
    // without one is the station or the link failing (the vehicle's failsafe acts soon after).
    cell(row, 9, sp == null ? "—" : Number(sp).toFixed(2), sp != null && sp > 0.5);
    cell(row, 10, age === null ? "—" : age.toFixed(1), age !== null && age > 2);
  }
  for (const [sysid, row] of rows) {
    if (!model.vehicles.has(sysid)) { row.remove(); rows.delete(sysid); }
  }
}

function replayControls() {
  if (!replay) return;
  const seek = $("seek");
  const pos = position();
  if (!seek.matches(":active")) seek.value = String(pos);
  $("position").textContent = `${pos.toFixed(1)} / ${replay.duration.toFixed(1)} s`;
}

// --------------------------------------------------------------------------- the frame

let lastFrame = null;
function frame(perf) {
  requestAnimationFrame(frame);
  const t0 = performance.now();
  const batch = pending;
  const n = batch.length / 2;
  if (n) {
    pending = [];
    for (let i = 0; i < batch.length; i += 2) {
      let obj;
      try {
        obj = JSON.parse(batch[i + 1]);
      } catch {
        model.undecoded += 1;
        continue;
      }
      if (obj.key === `${prefix}/detection`) detections += 1;
      model.apply(batch[i], obj);
    }
    lastEventPerf = t0;
  }
  const now = dataNow(t0);
  if (model.changed) {
    window.dashboard.markers = drawTopView($("top"), model, world, {rings: $("rings").checked});
    model.changed = false;
  }
  if (detections !== drawnDetections) {
    drawStatistic($("statistic"), model);
    drawBounds($("bounds"), model);
    drawnDetections = detections;
  }
  if (t0 - lastTable >= TABLE_PERIOD_MS) {
    banner(model.detection);
    numbers(model.detection);
    alerts(now);
    table(now);
    replayControls();
    lastTable = t0;
  }
  record(performance.now() - t0, lastFrame === null ? null : perf - lastFrame, n);
  lastFrame = perf;
}

// --------------------------------------------------------------------------- start

async function getJson(path) {
  try {
    const r = await fetch(path, {headers: {Accept: "application/json"}});
    return r.ok ? await r.json() : null;
  } catch {
    return null;
  }
}

$("rings").addEventListener("change", () => { model.changed = true; });
new ResizeObserver(() => { model.changed = true; drawnDetections = -1; }).observe($("top"));

if (!base) {
  [world, replay] = await Promise.all([getJson("/scenario.json"), getJson("/replay.json")]);
}
if (world && !world.workspace) world = null;
if (replay) {
  $("replay").hidden = false;
  speed = replay.speed ?? 1;
  const sel = $("speed");
  if (![...sel.options].some((o) => Number(o.value) === speed)) {
    sel.add(new Option(`${speed}x`, String(speed)));
  }
  sel.value = String(speed);
  $("seek").max = String(replay.duration);
  $("seek").addEventListener("change", (e) => {
    paused = false;
    $("play").textContent = "pause";
    open(Number(e.target.value));
  });
  $("play").addEventListener("click", () => {
    paused = !paused;
    $("play").textContent = paused ? "play" : "pause";
    if (paused) { source.close(); setStatus("connecting", "paused"); } else open(position());
  });
  sel.addEventListener("change", () => { speed = Number(sel.value); if (!paused) open(position()); });
  open(0);
} else {
  open(0);
  // The latest sample of every key, for a page opened in the middle of a run; a key the stream
  // has delivered meanwhile keeps the stream's newer sample.
  const snapshot = await getJson(`${base}/${expr}`);
  if (Array.isArray(snapshot)) {
    const fresh = snapshot.filter((s) => s && !model.seen.has(s.key));
    pending.unshift(...fresh.flatMap((s) => ["PUT", JSON.stringify(s)]));
  }
}
requestAnimationFrame(frame);
