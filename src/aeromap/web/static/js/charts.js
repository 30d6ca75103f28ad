// Charts: uPlot time series, a local track map, a validity timeline (plain canvas).
import { el } from './ui.js';

export const PALETTE = ['#0e7c6b', '#d9822b', '#3b6fb6', '#a23b72', '#6a8d1f', '#7b5ea7', '#c0392b', '#1b9aaa'];

function fitWidth(node, fallback = 600) { return Math.max(280, Math.floor(node.getBoundingClientRect().width || fallback)); }

// A time-series chart. series: [{label, values, color, points}]; returns {plot, destroy}.
export function timeChart(target, t, series, { height = 220, yLabel = '', xLabel = 'time since start (s)' } = {}) {
  const opts = {
    width: fitWidth(target), height,
    cursor: { drag: { x: true, y: false } },
    scales: { x: { time: false } },
    legend: { live: true },
    axes: [
      { label: xLabel, stroke: '#66737f', grid: { stroke: '#eef1f3' }, ticks: { stroke: '#dde3e8' }, labelSize: 18 },
      { label: yLabel, stroke: '#66737f', grid: { stroke: '#eef1f3' }, ticks: { stroke: '#dde3e8' }, labelSize: 18, size: 62 },
    ],
    series: [{ label: 't (s)', value: (u, v) => (v === null || v === undefined ? '–' : v.toFixed(2)) },
      ...series.map((s, i) => ({
        label: s.label, stroke: s.color || PALETTE[i % PALETTE.length], width: s.points ? 0 : 1.4,
        fill: s.fill, spanGaps: false,
        value: (u, v) => (v === null || v === undefined ? '–' : Math.abs(v) >= 100 ? v.toFixed(1) : v.toFixed(3)),
        ...(s.points ? { paths: () => null, points: { show: true, size: s.size || 5, stroke: s.color, fill: s.color } } : { points: { show: false } }),
      }))],
  };
  const plot = new uPlot(opts, [t, ...series.map((s) => s.values)], target);
  const ro = new ResizeObserver(() => plot.setSize({ width: fitWidth(target), height }));
  ro.observe(target);
  return { plot, destroy: () => { ro.disconnect(); plot.destroy(); } };
}

function niceStep(span, target = 6) {
  const raw = span / target, p = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const m of [1, 2, 5, 10]) if (raw <= m * p) return m * p;
  return 10 * p;
}

function hiDPI(canvas) {
  const r = canvas.getBoundingClientRect(), dpr = window.devicePixelRatio || 1;
  canvas.width = Math.max(1, Math.round(r.width * dpr)); canvas.height = Math.max(1, Math.round(r.height * dpr));
  const g = canvas.getContext('2d');
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  return { g, w: r.width, h: r.height };
}

function timeColor(f) {  // dark teal -> amber along the flight
  const a = [14, 124, 107], b = [217, 130, 43];
  return `rgb(${a.map((v, i) => Math.round(v + (b[i] - v) * f)).join(',')})`;
}

// A track in local metres (east right, north up) with a grid, a scale bar and start/end marks.
// draw({e, n, marker: {e, n, yawDeg}}) can be called again (the live map).
export function trackMap(canvas) {
  function draw({ e = [], n = [], marker = null, note = '' } = {}) {
    const { g, w, h } = hiDPI(canvas);
    g.clearRect(0, 0, w, h);
    const pts = [];
    for (let i = 0; i < e.length; i++) if (e[i] !== null && n[i] !== null) pts.push([e[i], n[i]]);
    if (marker) pts.push([marker.e, marker.n]);
    if (!pts.length) { g.fillStyle = '#8a96a0'; g.font = '13px system-ui'; g.textAlign = 'center'; g.fillText(note || 'no position yet', w / 2, h / 2); return; }
    let [x0, x1, y0, y1] = [Infinity, -Infinity, Infinity, -Infinity];
    for (const [x, y] of pts) { x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); }
    const span = Math.max(x1 - x0, y1 - y0, 10) * 1.15, pad = 28;
    const s = Math.min((w - 2 * pad) / span, (h - 2 * pad) / span);
    const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
    const X = (x) => w / 2 + (x - cx) * s, Y = (y) => h / 2 - (y - cy) * s;
    const step = niceStep(Math.max(w, h) / s);
    g.strokeStyle = '#e8ecef'; g.lineWidth = 1; g.fillStyle = '#9aa5ae'; g.font = '11px system-ui';
    for (let x = Math.floor((cx - w / s) / step) * step; x <= cx + w / s; x += step) { g.beginPath(); g.moveTo(X(x), 0); g.lineTo(X(x), h); g.stroke(); }
    for (let y = Math.floor((cy - h / s) / step) * step; y <= cy + h / s; y += step) { g.beginPath(); g.moveTo(0, Y(y)); g.lineTo(w, Y(y)); g.stroke(); }
    const m = pts.length - (marker ? 1 : 0);
    g.lineWidth = 2; g.lineCap = 'round';
    for (let i = 1; i < m; i++) {
      g.strokeStyle = timeColor(i / m); g.beginPath(); g.moveTo(X(pts[i - 1][0]), Y(pts[i - 1][1])); g.lineTo(X(pts[i][0]), Y(pts[i][1])); g.stroke();
    }
    if (m) {
      g.fillStyle = '#0e7c6b'; g.beginPath(); g.arc(X(pts[0][0]), Y(pts[0][1]), 5, 0, 7); g.fill();
      g.fillStyle = '#d9822b'; g.beginPath(); g.rect(X(pts[m - 1][0]) - 4, Y(pts[m - 1][1]) - 4, 8, 8); g.fill();
    }
    if (marker) {
      const a = ((marker.yawDeg || 0) * Math.PI) / 180, px = X(marker.e), py = Y(marker.n);
      g.save(); g.translate(px, py); g.rotate(a);
      g.fillStyle = '#c0392b'; g.strokeStyle = '#fff'; g.lineWidth = 2;
      g.beginPath(); g.moveTo(0, -13); g.lineTo(8, 9); g.lineTo(0, 4); g.lineTo(-8, 9); g.closePath(); g.stroke(); g.fill(); g.restore();
    }
    const bar = niceStep(span / 2.5, 1);  // scale bar
    g.strokeStyle = '#1c2630'; g.fillStyle = '#1c2630'; g.lineWidth = 2;
    g.beginPath(); g.moveTo(14, h - 14); g.lineTo(14 + bar * s, h - 14); g.stroke();
    g.font = '11px system-ui'; g.textAlign = 'left'; g.fillText(`${bar} m`, 14, h - 20);
    g.textAlign = 'right'; g.fillText('N ↑', w - 12, 18);
    if (note) { g.textAlign = 'right'; g.fillStyle = '#66737f'; g.fillText(note, w - 12, h - 12); }
  }
  return { draw };
}

// Rows of valid intervals over the flight's span.
export function validityTimeline(canvas, { rows, start, end }) {
  const draw = () => {
    const { g, w, h } = hiDPI(canvas);
    const names = Object.keys(rows), left = 86, right = 12, top = 8, rowH = (h - top - 26) / names.length;
    const X = (t) => left + ((t - start) / Math.max(1e-9, end - start)) * (w - left - right);
    g.clearRect(0, 0, w, h); g.font = '12px system-ui';
    names.forEach((name, i) => {
      const y = top + i * rowH;
      g.fillStyle = '#f0f2f4'; g.fillRect(left, y + 4, w - left - right, rowH - 8);
      g.fillStyle = name === 'all three' ? '#0e7c6b' : PALETTE[(i + 1) % PALETTE.length];
      for (const [a, b] of rows[name]) g.fillRect(X(a), y + 4, Math.max(1, X(b) - X(a)), rowH - 8);
      g.fillStyle = '#1c2630'; g.textAlign = 'right'; g.fillText(name, left - 8, y + rowH / 2 + 4);
    });
    g.fillStyle = '#66737f'; g.textAlign = 'center';
    const step = niceStep(end - start);
    for (let t = Math.ceil(start / step) * step; t <= end; t += step) g.fillText(`${Math.round(t)} s`, X(t), h - 8);
  };
  draw();
  const ro = new ResizeObserver(draw); ro.observe(canvas);
  return { destroy: () => ro.disconnect() };
}

export function chartCard(title, note = '') {
  const body = el('div', { class: 'chart' });
  const card = el('div', { class: 'card' }, el('div', { class: 'chart-title' }, el('h2', {}, title), el('span', { class: 'muted' }, note)), body);
  return { card, body };
}
