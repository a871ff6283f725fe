// Canvas drawing: the top view (ENU x to the right, y up) and the detection charts.

const COLORS = ["#1f77b4", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f"];
export const colorOf = (sysid) => COLORS[(sysid - 1) % COLORS.length];
const TARGET = "#d62728";

// Fit a canvas to its CSS box at the device's pixel ratio; the 2-D context in CSS pixels.
export function fitCanvas(canvas) {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(canvas.clientWidth * dpr));
  const h = Math.max(1, Math.round(canvas.clientHeight * dpr));
  if (canvas.width !== w || canvas.height !== h) {
    canvas.width = w;
    canvas.height = h;
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  return {ctx, w: canvas.clientWidth, h: canvas.clientHeight};
}

// The metres-to-pixels map of a view of bounds {minX, maxX, minY, maxY} in a w x h box.
function viewOf(b, w, h, pad = 24) {
  const sx = (w - 2 * pad) / Math.max(b.maxX - b.minX, 1e-6);
  const sy = (h - 2 * pad) / Math.max(b.maxY - b.minY, 1e-6);
  const s = Math.min(sx, sy);
  const cx = (b.minX + b.maxX) / 2, cy = (b.minY + b.maxY) / 2;
  return {s, px: (x) => w / 2 + (x - cx) * s, py: (y) => h / 2 - (y - cy) * s};
}

// The region the top view shows: the world's geofence, else everything seen with a margin.
export function viewBounds(world, model) {
  if (world) {
    const [x0, y0] = world.workspace.min, [x1, y1] = world.workspace.max;
    return {minX: x0, maxX: x1, minY: y0, maxY: y1};
  }
  const b = model.bounds ?? {minX: -5, maxX: 5, minY: -5, maxY: 5};
  const m = Math.max(2, 0.1 * Math.max(b.maxX - b.minX, b.maxY - b.minY));
  return {minX: b.minX - m, maxX: b.maxX + m, minY: b.minY - m, maxY: b.maxY + m};
}

function drawWorld(ctx, world, v) {
  const [x0, y0] = world.workspace.min, [x1, y1] = world.workspace.max;
  ctx.fillStyle = "#fbfbf8";
  ctx.fillRect(v.px(x0), v.py(y1), (x1 - x0) * v.s, (y1 - y0) * v.s);
  ctx.strokeStyle = "#b22";
  ctx.lineWidth = 2;
  ctx.setLineDash([8, 4]);
  ctx.strokeRect(v.px(x0), v.py(y1), (x1 - x0) * v.s, (y1 - y0) * v.s);
  ctx.setLineDash([]);
  ctx.fillStyle = "#b22";
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillText(`geofence (${world.name})`, v.px(x0) + 4, v.py(y1) + 13);
  ctx.fillStyle = "#8a8f98";
  ctx.strokeStyle = "#5a5f68";
  ctx.lineWidth = 1;
  for (const o of world.obstacles) {
    const [cx, cy] = o.center;
    ctx.beginPath();
    if (o.kind === "box") {
      const [sx, sy] = o.size;
      ctx.rect(v.px(cx - sx / 2), v.py(cy + sy / 2), sx * v.s, sy * v.s);
    } else {
      ctx.arc(v.px(cx), v.py(cy), o.radius * v.s, 0, 2 * Math.PI);
    }
    ctx.fill();
    ctx.stroke();
  }
}

function drawGrid(ctx, b, v, w, h) {
  const span = Math.max(b.maxX - b.minX, b.maxY - b.minY);
  const step = span > 60 ? 10 : span > 15 ? 5 : 1;
  ctx.strokeStyle = "#eceef1";
  ctx.lineWidth = 1;
  ctx.beginPath();
  for (let x = Math.ceil((b.minX - span) / step) * step; x <= b.maxX + span; x += step) {
    ctx.moveTo(v.px(x), 0); ctx.lineTo(v.px(x), h);
  }
  for (let y = Math.ceil((b.minY - span) / step) * step; y <= b.maxY + span; y += step) {
    ctx.moveTo(0, v.py(y)); ctx.lineTo(w, v.py(y));
  }
  ctx.stroke();
  ctx.fillStyle = "#99a";
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillText(`grid ${step} m · x east →, y north ↑`, 6, h - 6);
}

function trailPath(ctx, trail, v) {
  let first = true;
  ctx.beginPath();
  trail.forEach((x, y) => {
    if (first) { ctx.moveTo(v.px(x), v.py(y)); first = false; } else ctx.lineTo(v.px(x), v.py(y));
  });
  ctx.stroke();
}

// Draw the top view; returns the pixel position of each vehicle's marker (sysid -> [x, y]).
export function drawTopView(canvas, model, world, opts) {
  const {ctx, w, h} = fitCanvas(canvas);
  ctx.clearRect(0, 0, w, h);
  const b = viewBounds(world, model);
  const v = viewOf(b, w, h);
  drawGrid(ctx, b, v, w, h);
  if (world) drawWorld(ctx, world, v);
  const d1 = world?.d1_m ?? 1.5, d2 = world?.d2_m ?? 0.5;
  // The target: trail, d2 ring, marker.
  const tgt = model.target;
  if (tgt?.track) {
    ctx.strokeStyle = "rgba(214, 39, 40, 0.45)";
    ctx.lineWidth = 1.5;
    trailPath(ctx, tgt.trail, v);
    const [x, y] = tgt.track.pos_enu;
    const X = v.px(x), Y = v.py(y);
    if (opts.rings) {
      ctx.strokeStyle = TARGET;
      ctx.setLineDash([3, 3]);
      ctx.beginPath(); ctx.arc(X, Y, d2 * v.s, 0, 2 * Math.PI); ctx.stroke();
      ctx.setLineDash([]);
    }
    ctx.fillStyle = TARGET;
    ctx.beginPath();
    ctx.moveTo(X, Y - 8); ctx.lineTo(X + 8, Y); ctx.lineTo(X, Y + 8); ctx.lineTo(X - 8, Y);
    ctx.closePath(); ctx.fill();
    ctx.font = "bold 11px system-ui, sans-serif";
    ctx.fillText("target", X + 10, Y + 4);
  }
  const vehicles = [...model.vehicles.values()];
  ctx.lineWidth = 1.2;
  for (const veh of vehicles) {
    ctx.strokeStyle = colorOf(veh.sysid) + "99";
    trailPath(ctx, veh.trail, v);
  }
  const markers = {};
  for (const veh of vehicles) {
    const s = veh.state, c = colorOf(veh.sysid);
    const [x, y] = s.pos_enu;
    const X = v.px(x), Y = v.py(y);
    markers[veh.sysid] = [X, Y];
    const goal = model.goalOf(veh);
    if (goal) {
      const GX = v.px(goal[0]), GY = v.py(goal[1]);
      ctx.strokeStyle = c;
      ctx.setLineDash([2, 3]);
      ctx.beginPath(); ctx.moveTo(X, Y); ctx.lineTo(GX, GY); ctx.stroke();
      ctx.setLineDash([]);
      ctx.beginPath(); ctx.arc(GX, GY, 4, 0, 2 * Math.PI); ctx.stroke();
    }
    if (opts.rings) {
      ctx.strokeStyle = c + "aa";
      ctx.setLineDash([5, 4]);
      ctx.beginPath(); ctx.arc(X, Y, d1 * v.s, 0, 2 * Math.PI); ctx.stroke();
      ctx.setLineDash([]);
    }
    // The heading: a triangle along yaw_enu (counter-clockwise from east).
    const yaw = Number(s.yaw_enu) || 0;
    const r = 9;
    ctx.save();
    ctx.translate(X, Y);
    ctx.rotate(-yaw);
    ctx.beginPath();
    ctx.moveTo(r, 0); ctx.lineTo(-r * 0.7, r * 0.6); ctx.lineTo(-r * 0.4, 0); ctx.lineTo(-r * 0.7, -r * 0.6);
    ctx.closePath();
    ctx.fillStyle = s.link_up === false ? "#fff" : c;
    ctx.fill();
    ctx.strokeStyle = s.link_up === false ? "#d00" : "#222";
    ctx.lineWidth = 1;
    ctx.stroke();
    ctx.restore();
    ctx.fillStyle = "#222";
    ctx.font = "bold 11px system-ui, sans-serif";
    ctx.fillText(String(veh.sysid), X + 10, Y - 8);
  }
  if (!world) {
    ctx.fillStyle = "#999";
    ctx.font = "12px system-ui, sans-serif";
    ctx.fillText("no world (GET /scenario.json): view fitted to the data", 6, 16);
  }
  return markers;
}

// --------------------------------------------------------------------------- charts

function axes(ctx, box, xmax, ylab) {
  ctx.strokeStyle = "#999";
  ctx.lineWidth = 1;
  ctx.strokeRect(box.x, box.y, box.w, box.h);
  ctx.fillStyle = "#555";
  ctx.font = "11px system-ui, sans-serif";
  const step = xmax > 120 ? 30 : xmax > 40 ? 10 : 5;
  for (let t = 0; t <= xmax; t += step) {
    const X = box.x + (t / xmax) * box.w;
    ctx.fillText(String(t), Math.min(X - 4, box.x + box.w - 14), box.y + box.h + 12);
  }
  ctx.fillText(ylab, box.x + 4, box.y + 12);
}

function deadlineMarks(ctx, box, xmax, det) {
  const mark = (t, color, label) => {
    if (t === null || t === undefined || !Number.isFinite(t)) return;
    const X = box.x + Math.min(t / xmax, 1) * box.w;
    ctx.strokeStyle = color;
    ctx.setLineDash([4, 3]);
    ctx.beginPath(); ctx.moveTo(X, box.y); ctx.lineTo(X, box.y + box.h); ctx.stroke();
    ctx.setLineDash([]);
    ctx.fillStyle = color;
    ctx.fillText(label, Math.min(X + 3, box.x + box.w - 48), box.y + box.h - 4);
  };
  mark(det.deadline_s, "#555", "deadline");
  mark(det.decided_at_s, "#000", "decided");
}

// The LRT statistic against its threshold over the window's elapsed time, with the sequential
// rule's stops (dotted) when it runs; stretches without a finite threshold (infeasible: null in
// the payload) are shaded and labelled, never plotted.
export function drawStatistic(canvas, model) {
  const {ctx, w, h} = fitCanvas(canvas);
  ctx.clearRect(0, 0, w, h);
  const box = {x: 8, y: 8, w: w - 16, h: h - 26};
  const hist = model.history, det = model.detection;
  if (!det || !hist.length) {
    ctx.fillStyle = "#999"; ctx.font = "12px system-ui, sans-serif";
    ctx.fillText("no detection yet", box.x + 8, box.y + 20);
    return;
  }
  const xmax = Math.max(det.deadline_s || 0, hist[hist.length - 1].e, 1);
  let lo = Infinity, hi = -Infinity;
  for (const p of hist) {
    if (Number.isFinite(p.s)) { lo = Math.min(lo, p.s); hi = Math.max(hi, p.s); }
    for (const y of [p.j, p.up, p.low]) {
      if (y !== null && y !== undefined && Number.isFinite(y)) { lo = Math.min(lo, y); hi = Math.max(hi, y); }
    }
  }
  if (!(hi > lo)) { lo -= 1; hi += 1; }
  const pad = 0.08 * (hi - lo);
  lo -= pad; hi += pad;
  const X = (e) => box.x + (e / xmax) * box.w;
  const Y = (y) => box.y + box.h - ((y - lo) / (hi - lo)) * box.h;
  // Infeasible stretches.
  ctx.fillStyle = "rgba(150, 150, 150, 0.18)";
  let start = null, labelled = false;
  const shade = (a, b) => {
    ctx.fillRect(X(a), box.y, Math.max(X(b) - X(a), 1), box.h);
    if (!labelled && X(b) - X(a) > 70) {
      ctx.fillStyle = "#777"; ctx.font = "11px system-ui, sans-serif";
      ctx.fillText("infeasible: no finite threshold", X(a) + 4, box.y + box.h / 2);
      ctx.fillStyle = "rgba(150, 150, 150, 0.18)";
      labelled = true;
    }
  };
  for (const p of hist) {
    if (p.j === null && start === null) start = p.e;
    if (p.j !== null && start !== null) { shade(start, p.e); start = null; }
  }
  if (start !== null) shade(start, hist[hist.length - 1].e);
  axes(ctx, box, xmax, "LRT statistic (blue) vs threshold J (red), sequential stops (dotted) · s since the window opened");
  ctx.save();
  ctx.beginPath(); ctx.rect(box.x, box.y, box.w, box.h); ctx.clip();
  const line = (get, color, dash) => {
    ctx.strokeStyle = color; ctx.lineWidth = 1.8; ctx.setLineDash(dash);
    ctx.beginPath();
    let pen = false;
    for (const p of hist) {
      const y = get(p);
      if (y === null || !Number.isFinite(y)) { pen = false; continue; }
      if (pen) ctx.lineTo(X(p.e), Y(y)); else { ctx.moveTo(X(p.e), Y(y)); pen = true; }
    }
    ctx.stroke();
    ctx.setLineDash([]);
  };
  line((p) => p.up, "#555", [2, 3]);
  line((p) => p.low, "#555", [2, 3]);
  line((p) => p.j, TARGET, [6, 3]);
  line((p) => p.s, "#1f77b4", []);
  ctx.restore();
  deadlineMarks(ctx, box, xmax, det);
}

// PFA and PMD bounds (log scale, 1e-6 .. 1) and the projected PMD bound at the deadline.
export function drawBounds(canvas, model) {
  const {ctx, w, h} = fitCanvas(canvas);
  ctx.clearRect(0, 0, w, h);
  const box = {x: 8, y: 8, w: w - 16, h: h - 26};
  const hist = model.history, det = model.detection;
  if (!det || !hist.length) return;
  const xmax = Math.max(det.deadline_s || 0, hist[hist.length - 1].e, 1);
  const LO = -6;
  const X = (e) => box.x + (e / xmax) * box.w;
  const Y = (p) => box.y + (Math.max(Math.log10(Math.max(p, 1e-300)), LO) / LO) * box.h;
  ctx.strokeStyle = "#eee";
  ctx.beginPath();
  for (let k = -1; k > LO; k--) { ctx.moveTo(box.x, Y(10 ** k)); ctx.lineTo(box.x + box.w, Y(10 ** k)); }
  ctx.stroke();
  axes(ctx, box, xmax, "bounds (log, 1e-6..1): PFA (orange), PMD (green), PMD projected (dashed)");
  ctx.fillStyle = "#888";
  for (let k = -2; k > LO; k -= 2) ctx.fillText(`1e${k}`, box.x + box.w - 30, Y(10 ** k) - 2);
  const line = (get, color, dash) => {
    ctx.strokeStyle = color; ctx.lineWidth = 1.8; ctx.setLineDash(dash);
    ctx.beginPath();
    let pen = false;
    for (const p of hist) {
      const y = get(p);
      if (y === null || !Number.isFinite(y)) { pen = false; continue; }
      if (pen) ctx.lineTo(X(p.e), Y(y)); else { ctx.moveTo(X(p.e), Y(y)); pen = true; }
    }
    ctx.stroke();
    ctx.setLineDash([]);
  };
  line((p) => p.pfa, "#ff7f0e", []);
  line((p) => p.pmd, "#2ca02c", []);
  line((p) => p.proj, "#2ca02c", [5, 4]);
  deadlineMarks(ctx, box, xmax, det);
}
