// apc-gateway HMI: a small time-trend chart on a canvas (no third-party library).
//   const t = new Trend(canvas, { window: 600, series: [{ key: "y1", label: "y1", color: "#1f5fbf" },
//     { key: "ysp:y1", label: "y1 sp", color: "#1f5fbf", dash: [6, 4] }] });
//   t.push(time, { "y1": 5.1, "ysp:y1": 6 });  t.setLines([{ value: 9.5, color: "#b3261e", label: "hi" }]);
// The newest point is at the right edge; the window scrolls with the newest time seen.
"use strict";

class Trend {
  constructor(canvas, opts) {
    this.canvas = canvas;
    this.window = opts.window || 600;
    this.series = opts.series || [];
    this.unit = opts.unit || "";
    this.lines = [];
    this.data = new Map(this.series.map((s) => [s.key, []]));
    this.tmax = 0;
    this.maxPoints = opts.maxPoints || 20000;
    this.pending = false;
    canvas.trend = this; // tests and the console can read the data
    new ResizeObserver(() => this.redraw()).observe(canvas);
  }

  addSeries(s) {
    if (this.data.has(s.key)) return;
    this.series.push(s);
    this.data.set(s.key, []);
  }

  setWindow(seconds) { this.window = seconds; this.redraw(); }

  setLines(lines) { this.lines = lines.filter((l) => l.value !== null && l.value !== undefined && Number.isFinite(l.value)); this.redraw(); }

  clear() { for (const arr of this.data.values()) arr.length = 0; this.tmax = 0; this.redraw(); }

  push(t, values) {
    if (!Number.isFinite(t)) return;
    for (const [key, v] of Object.entries(values)) {
      const arr = this.data.get(key);
      if (!arr) continue;
      if (arr.length && t < arr[arr.length - 1][0]) continue; // out of order: drop
      arr.push([t, v === null || v === undefined ? NaN : v]);
      if (arr.length > this.maxPoints) arr.splice(0, arr.length - this.maxPoints);
    }
    this.tmax = Math.max(this.tmax, t);
    this.redraw();
  }

  last(key) {
    const arr = this.data.get(key);
    return arr && arr.length ? arr[arr.length - 1] : null;
  }

  values(key, seconds) {
    const arr = this.data.get(key) || [];
    const t0 = this.tmax - (seconds || this.window);
    return arr.filter((p) => p[0] >= t0);
  }

  redraw() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => { this.pending = false; this.draw(); });
  }

  draw() {
    const c = this.canvas;
    const dpr = window.devicePixelRatio || 1;
    const w = c.clientWidth, h = c.clientHeight;
    if (!w || !h) return;
    if (c.width !== Math.round(w * dpr) || c.height !== Math.round(h * dpr)) {
      c.width = Math.round(w * dpr); c.height = Math.round(h * dpr);
    }
    const g = c.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, w, h);
    const left = 58, right = 10, top = 22, bottom = 22;
    const pw = w - left - right, ph = h - top - bottom;
    const t1 = this.tmax || Date.now() / 1000, t0 = t1 - this.window;
    let lo = Infinity, hi = -Infinity;
    for (const s of this.series) {
      for (const [t, v] of this.data.get(s.key)) if (t >= t0 && Number.isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    }
    for (const l of this.lines) { lo = Math.min(lo, l.value); hi = Math.max(hi, l.value); }
    if (!Number.isFinite(lo)) { lo = 0; hi = 1; }
    if (hi - lo < 1e-9) { lo -= 0.5; hi += 0.5; }
    const pad = (hi - lo) * 0.06; lo -= pad; hi += pad;
    const X = (t) => left + ((t - t0) / this.window) * pw;
    const Y = (v) => top + (1 - (v - lo) / (hi - lo)) * ph;
    // grid and axes
    g.font = "11px system-ui, sans-serif";
    g.strokeStyle = "#e1e4e8"; g.fillStyle = "#5d6873"; g.lineWidth = 1;
    const ystep = niceStep((hi - lo) / 5);
    for (let v = Math.ceil(lo / ystep) * ystep; v <= hi; v += ystep) {
      const y = Math.round(Y(v)) + 0.5;
      g.beginPath(); g.moveTo(left, y); g.lineTo(left + pw, y); g.stroke();
      g.textAlign = "right"; g.textBaseline = "middle";
      g.fillText(fmtTick(v, ystep), left - 6, y);
    }
    const tstep = niceTime(this.window / 6);
    for (let t = Math.ceil(t0 / tstep) * tstep; t <= t1; t += tstep) {
      const x = Math.round(X(t)) + 0.5;
      g.beginPath(); g.moveTo(x, top); g.lineTo(x, top + ph); g.stroke();
      g.textAlign = "center"; g.textBaseline = "top";
      g.fillText(new Date(t * 1000).toLocaleTimeString([], { hour12: false }), x, top + ph + 5);
    }
    g.strokeStyle = "#9aa3ad"; g.strokeRect(left + 0.5, top + 0.5, pw, ph);
    if (this.unit) { g.textAlign = "left"; g.textBaseline = "top"; g.fillText(this.unit, 4, 4); }
    // limit lines
    for (const l of this.lines) {
      const y = Y(l.value);
      g.save(); g.strokeStyle = l.color || "#b3261e"; g.setLineDash(l.dash || [3, 3]); g.lineWidth = 1;
      g.beginPath(); g.moveTo(left, y); g.lineTo(left + pw, y); g.stroke(); g.restore();
      if (l.label) { g.fillStyle = l.color || "#b3261e"; g.textAlign = "right"; g.textBaseline = "bottom"; g.fillText(l.label, left + pw - 3, y - 2); }
    }
    // series
    g.save(); g.beginPath(); g.rect(left, top, pw, ph); g.clip();
    for (const s of this.series) {
      const arr = this.data.get(s.key);
      g.strokeStyle = s.color; g.lineWidth = s.width || 1.6; g.setLineDash(s.dash || []);
      g.beginPath();
      let open = false;
      for (const [t, v] of arr) {
        if (t < t0 - this.window * 0.02) continue;
        if (!Number.isFinite(v)) { open = false; continue; }
        const x = X(t), y = Y(v);
        if (!open) { g.moveTo(x, y); open = true; } else g.lineTo(x, y);
      }
      g.stroke();
    }
    g.restore();
    // legend
    let x = left + 4;
    g.textAlign = "left"; g.textBaseline = "middle"; g.setLineDash([]);
    for (const s of this.series) {
      g.strokeStyle = s.color; g.lineWidth = 2; g.setLineDash(s.dash || []);
      g.beginPath(); g.moveTo(x, 11); g.lineTo(x + 16, 11); g.stroke(); g.setLineDash([]);
      g.fillStyle = "#1d2329"; g.fillText(s.label, x + 20, 11);
      x += 28 + g.measureText(s.label).width;
    }
  }
}

function niceStep(raw) {
  if (!(raw > 0)) return 1;
  const p = Math.pow(10, Math.floor(Math.log10(raw)));
  const f = raw / p;
  return (f < 1.5 ? 1 : f < 3 ? 2 : f < 7 ? 5 : 10) * p;
}

function niceTime(raw) {
  const steps = [1, 2, 5, 10, 15, 30, 60, 120, 300, 600, 900, 1800, 3600, 7200, 14400, 28800, 86400];
  return steps.find((s) => s >= raw) || 86400;
}

function fmtTick(v, step) {
  const d = step >= 1 ? 0 : Math.min(6, Math.ceil(-Math.log10(step)));
  return Math.abs(v) >= 1e5 ? v.toExponential(1) : v.toFixed(d);
}

const PALETTE = ["#1f5fbf", "#c2410c", "#15803d", "#7e22ce", "#0e7490", "#a16207"];
