// The fleet as the page knows it, built from events in the Zenoh REST plugin's format
// ({key, value, encoding, timestamp}). No drawing and no DOM here: main.js feeds it once per
// animation frame with the events that arrived since the last one, then draws what it holds.

export const TRAIL_POINTS = 400;
const TRAIL_STEP_M = 0.05; // a trail point closer than this to the last one adds nothing visible
const HISTORY_POINTS = 4000;
const AUTO_MODES = new Set(["AUTO.RTL", "AUTO.LAND", "AUTO.LOITER", "AUTO.PRECLAND", "POSCTL", "ALTCTL"]);
export const STALE_S = 2.0;
const REFUSED_RECENT_S = 5.0;
// The LRT's own bookkeeping (a batch outside the window, or after the decision): counted in the
// detection panel, not an alert. Every other reason is a check of the station refusing data.
export const ROUTINE_REFUSALS = new Set(["before_window", "after_deadline", "after_decision"]);

// A Zenoh timestamp "<NTP64>/<id>" as Unix seconds (the upper 32 bits are the seconds), or null.
export function timestampSeconds(ts) {
  if (typeof ts !== "string") return null;
  const head = ts.split("/", 1)[0];
  if (!/^\d+$/.test(head)) return null;
  const n = BigInt(head);
  return Number(n >> 32n) + Number(n & 0xffffffffn) / 4294967296;
}

// A fixed-length ring of (x, y) points, oldest overwritten first.
class Trail {
  constructor(n = TRAIL_POINTS) {
    this.xy = new Float64Array(2 * n);
    this.n = n;
    this.len = 0;
    this.head = 0;
  }
  push(x, y) {
    if (this.len) {
      const last = (this.head - 1 + this.n) % this.n;
      const dx = x - this.xy[2 * last], dy = y - this.xy[2 * last + 1];
      if (dx * dx + dy * dy < TRAIL_STEP_M * TRAIL_STEP_M) return;
    }
    this.xy[2 * this.head] = x;
    this.xy[2 * this.head + 1] = y;
    this.head = (this.head + 1) % this.n;
    if (this.len < this.n) this.len += 1;
  }
  // Calls f(x, y) for each point, oldest first.
  forEach(f) {
    const start = (this.head - this.len + this.n) % this.n;
    for (let i = 0; i < this.len; i++) {
      const k = (start + i) % this.n;
      f(this.xy[2 * k], this.xy[2 * k + 1]);
    }
  }
}

export class FleetModel {
  constructor(prefix) {
    this.prefix = prefix;
    this.reset();
  }

  reset() {
    this.vehicles = new Map(); // sysid -> {state, trail, ts, wasOffboard, sinceOffboard}
    this.target = null; // {track, trail, ts}
    this.formation = null;
    this.detection = null;
    this.history = []; // one point per Detection: {e, s, j, pfa, pmd, proj}
    this.alive = new Map(); // node -> true (PUT) or false (DELETE seen)
    this.refusedTotal = 0;
    this.refusedGrewAt = null;
    this.clock = null; // newest sample timestamp seen (s)
    this.events = 0;
    this.seen = new Set(); // keys with at least one event
    this.undecoded = 0;
    this.bounds = null; // {minX, maxX, minY, maxY} of everything seen, for a view without a world
    this.changed = true;
  }

  // One event: kind "PUT" or "DELETE", obj the REST plugin's object.
  apply(kind, obj) {
    this.events += 1;
    const key = obj.key;
    if (typeof key !== "string" || !key.startsWith(this.prefix + "/")) return;
    this.seen.add(key);
    const rest = key.slice(this.prefix.length + 1);
    const ts = timestampSeconds(obj.timestamp);
    if (ts !== null && (this.clock === null || ts > this.clock)) this.clock = ts;
    this.changed = true;
    if (rest.startsWith("alive/")) {
      this.alive.set(rest.slice(6), kind !== "DELETE");
      return;
    }
    if (kind === "DELETE") return;
    const v = obj.value;
    if (v === null || typeof v !== "object") {
      this.undecoded += 1; // not JSON: the REST plugin's base64 of bytes that did not parse
      return;
    }
    let m;
    if ((m = /^vehicle\/(\d+)\/state$/.exec(rest))) this._state(Number(m[1]), v, ts);
    else if (rest === "target/track") this._track(v, ts);
    else if (rest === "formation") this.formation = v;
    else if (rest === "detection") this._detection(v, ts);
  }

  _grow(x, y) {
    const b = this.bounds;
    if (!Number.isFinite(x) || !Number.isFinite(y)) return;
    if (b === null) this.bounds = {minX: x, maxX: x, minY: y, maxY: y};
    else {
      b.minX = Math.min(b.minX, x); b.maxX = Math.max(b.maxX, x);
      b.minY = Math.min(b.minY, y); b.maxY = Math.max(b.maxY, y);
    }
  }

  _state(sysid, v, ts) {
    let veh = this.vehicles.get(sysid);
    if (!veh) {
      veh = {sysid, state: null, trail: new Trail(), ts: null, wasOffboard: false};
      this.vehicles.set(sysid, veh);
    }
    veh.state = v;
    veh.ts = ts;
    if (v.mode === "OFFBOARD") veh.wasOffboard = true;
    const p = v.pos_enu;
    if (Array.isArray(p)) {
      veh.trail.push(p[0], p[1]);
      this._grow(p[0], p[1]);
    }
    if (Array.isArray(v.goal_enu)) this._grow(v.goal_enu[0], v.goal_enu[1]);
  }

  _track(v, ts) {
    if (!this.target) this.target = {track: null, trail: new Trail(), ts: null};
    this.target.track = v;
    this.target.ts = ts;
    const p = v.pos_enu;
    if (Array.isArray(p)) {
      this.target.trail.push(p[0], p[1]);
      this._grow(p[0], p[1]);
    }
  }

  _detection(v, ts) {
    this.detection = v;
    const refused = v.refused && typeof v.refused === "object"
      ? Object.entries(v.refused).filter(([k]) => !ROUTINE_REFUSALS.has(k))
        .reduce((a, [, n]) => a + (Number(n) || 0), 0) : 0;
    if (refused > this.refusedTotal) this.refusedGrewAt = ts ?? this.clock;
    this.refusedTotal = refused;
    const e = Number(v.elapsed_s);
    const last = this.history[this.history.length - 1];
    const point = {
      e, s: v.statistic, j: v.threshold ?? null, pfa: v.pfa_bound, pmd: v.pmd_bound,
      proj: v.pmd_bound_projected ?? null, up: v.early_upper ?? null, low: v.early_lower ?? null,
    };
    if (last && e < last.e) this.history.length = 0; // a new window (a restarted station)
    if (last && e === last.e) this.history[this.history.length - 1] = point;
    else this.history.push(point);
    if (this.history.length > HISTORY_POINTS) {
      // Halve the resolution of the older half: the plot keeps the whole window in bounded memory.
      const keep = this.history.slice(HISTORY_POINTS / 2);
      const old = this.history.slice(0, HISTORY_POINTS / 2).filter((_, i) => i % 2 === 0);
      this.history = old.concat(keep);
    }
  }

  // The goal of vehicle sysid: its state's goal_enu, else its slot of the formation.
  goalOf(veh) {
    if (Array.isArray(veh.state?.goal_enu)) return veh.state.goal_enu;
    const f = this.formation;
    if (f && Array.isArray(f.sysids)) {
      const k = f.sysids.indexOf(veh.sysid);
      if (k >= 0 && Array.isArray(f.goals_enu)) return f.goals_enu[k];
    }
    return null;
  }

  // The alerts that hold at data time now (s): [{kind, text}], most serious first.
  alerts(now, streamUp) {
    const out = [];
    if (!streamUp) out.push({kind: "router", text: "event stream lost: the dashboard or its router is down, retrying"});
    const d = this.detection;
    if (d && d.data_link_up === false) out.push({kind: "router", text: "the ground station lost its Zenoh router (data link down)"});
    for (const veh of [...this.vehicles.values()].sort((a, b) => a.sysid - b.sysid)) {
      const s = veh.state;
      if (s.link_up === false) out.push({kind: "link", text: `vehicle ${veh.sysid}: link lost`});
      else if (now !== null && veh.ts !== null && now - veh.ts > STALE_S) {
        out.push({kind: "link", text: `vehicle ${veh.sysid}: no state for ${(now - veh.ts).toFixed(1)} s`});
      }
      if (veh.wasOffboard && s.armed && AUTO_MODES.has(s.mode) && (!d || d.decision === "pending")) {
        out.push({kind: "failsafe", text: `vehicle ${veh.sysid}: left OFFBOARD for ${s.mode} during the window (failsafe?)`});
      }
    }
    for (const [node, up] of [...this.alive].sort()) {
      if (!up) out.push({kind: "link", text: `${node}: liveliness token gone`});
    }
    if (this.refusedTotal > 0) {
      const recent = this.refusedGrewAt !== null && now !== null && now - this.refusedGrewAt < REFUSED_RECENT_S;
      const by = Object.entries(d?.refused ?? {}).filter(([k, n]) => n > 0 && !ROUTINE_REFUSALS.has(k))
        .map(([k, n]) => `${k} ${n}`).join(", ");
      out.push({kind: recent ? "refused" : "refused-old",
                text: `${this.refusedTotal} count batch(es) refused${recent ? ", rising" : ""}: ${by}`});
    }
    return out;
  }
}
