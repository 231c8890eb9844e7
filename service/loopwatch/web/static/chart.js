// loopwatch web: a small hand-written canvas chart of a statistic and its band.
// lwChart(canvas, {t, statistic, lower, upper}, {marks: [{t, label, color}]}) draws the band as
// a filled area, the statistic as a line (log scale when it spans more than a decade, as a
// chi-squared statistic under a fault does), time on x (sample time, seconds).
"use strict";

function lwChart(canvas, series, options) {
  const opts = options || {};
  const dpr = window.devicePixelRatio || 1;
  const W = canvas.clientWidth, H = canvas.clientHeight;
  canvas.width = W * dpr;
  canvas.height = H * dpr;
  const g = canvas.getContext("2d");
  g.scale(dpr, dpr);
  g.clearRect(0, 0, W, H);
  const pad = {l: 64, r: 12, t: 12, b: 34};
  const t = series.t || [];
  const pts = [];
  for (let i = 0; i < t.length; i++) {
    pts.push({t: t[i], s: series.statistic[i], lo: series.lower[i], hi: series.upper[i]});
  }
  g.font = "12px system-ui, sans-serif";
  g.fillStyle = "#6b7485";
  if (pts.length < 2) {
    g.fillText("no statistic yet (training, or the window is not full)", pad.l, H / 2);
    return;
  }
  const ys = [];
  for (const p of pts) for (const v of [p.s, p.lo, p.hi]) if (typeof v === "number" && isFinite(v) && v > 0) ys.push(v);
  let yMin = Math.min(...ys), yMax = Math.max(...ys);
  const log = yMax / yMin > 10;
  const f = log ? Math.log10 : (v) => v;
  let a = f(yMin), b = f(yMax);
  if (a === b) { a -= 1; b += 1; }
  const span = b - a;
  a -= span * 0.05; b += span * 0.05;
  const t0 = pts[0].t, t1 = pts[pts.length - 1].t;
  const X = (v) => pad.l + (v - t0) / (t1 - t0 || 1) * (W - pad.l - pad.r);
  const Y = (v) => H - pad.b - (f(v) - a) / (b - a) * (H - pad.t - pad.b);
  // axes and ticks
  g.strokeStyle = "#d9dde4";
  g.lineWidth = 1;
  g.beginPath();
  g.moveTo(pad.l, pad.t); g.lineTo(pad.l, H - pad.b); g.lineTo(W - pad.r, H - pad.b);
  g.stroke();
  const yTicks = [];
  if (log) {
    // 1, 2, 5 in each decade while there are few decades, else the decades alone
    const steps = b - a < 3 ? [1, 2, 5] : [1];
    for (let e = Math.floor(a); e <= Math.ceil(b); e++) {
      for (const m of steps) { const v = m * Math.pow(10, e); if (f(v) >= a && f(v) <= b) yTicks.push(v); }
    }
  } else {
    const step = niceStep((b - a) / 5);
    for (let v = Math.ceil(a / step) * step; v <= b; v += step) yTicks.push(v);
  }
  g.textAlign = "right";
  g.textBaseline = "middle";
  for (const v of yTicks) {
    const y = Y(v);
    g.strokeStyle = "#eef0f3";
    g.beginPath(); g.moveTo(pad.l, y); g.lineTo(W - pad.r, y); g.stroke();
    g.fillStyle = "#6b7485";
    g.fillText(v >= 1e4 || (v < 0.01 && v > 0) ? v.toExponential(0) : String(+v.toFixed(2)), pad.l - 6, y);
  }
  g.textAlign = "center";
  g.textBaseline = "top";
  const xStep = niceStep((t1 - t0) / 6);
  for (let v = Math.ceil(t0 / xStep) * xStep; v <= t1; v += xStep) {
    g.fillStyle = "#6b7485";
    g.fillText(String(+v.toFixed(0)), X(v), H - pad.b + 6);
  }
  g.fillText("sample time t [s]", (pad.l + W - pad.r) / 2, H - 14);
  // the band of decision (11)
  g.fillStyle = "rgba(46, 125, 50, 0.15)";
  g.beginPath();
  let started = false;
  const band = pts.filter((p) => p.lo > 0 && p.hi > 0);
  for (const p of band) { if (!started) { g.moveTo(X(p.t), Y(p.hi)); started = true; } else g.lineTo(X(p.t), Y(p.hi)); }
  for (let i = band.length - 1; i >= 0; i--) g.lineTo(X(band[i].t), Y(band[i].lo));
  g.closePath();
  if (band.length) g.fill();
  // the statistic, red where it is above its band
  g.lineWidth = 1.5;
  for (let i = 1; i < pts.length; i++) {
    const p = pts[i - 1], q = pts[i];
    if (!(p.s > 0) || !(q.s > 0)) continue;
    g.strokeStyle = q.hi && q.s > q.hi ? "#c62828" : "#1a56b3";
    g.beginPath(); g.moveTo(X(p.t), Y(p.s)); g.lineTo(X(q.t), Y(q.s)); g.stroke();
  }
  for (const m of opts.marks || []) {
    if (m.t < t0 || m.t > t1) continue;
    g.strokeStyle = m.color || "#ef6c00";
    g.setLineDash([4, 3]);
    g.beginPath(); g.moveTo(X(m.t), pad.t); g.lineTo(X(m.t), H - pad.b); g.stroke();
    g.setLineDash([]);
    g.fillStyle = m.color || "#ef6c00";
    g.textAlign = "left";
    g.fillText(m.label, X(m.t) + 4, pad.t + 2);
  }
  g.textAlign = "left";
  g.fillStyle = "#1a56b3";
  g.fillText("statistic S (max per bucket)" + (log ? ", log scale" : ""), pad.l + 8, pad.t + 18);
  g.fillStyle = "#2e7d32";
  g.fillText("band [lower, upper]", pad.l + 8, pad.t + 34);
}

function niceStep(raw) {
  const p = Math.pow(10, Math.floor(Math.log10(raw || 1)));
  const m = raw / p;
  return (m < 1.5 ? 1 : m < 3 ? 2 : m < 7 ? 5 : 10) * p;
}
