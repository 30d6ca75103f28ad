// Small DOM and formatting helpers shared by the pages.

export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === 'class') node.className = v;
    else if (k === 'style' && typeof v === 'object') Object.assign(node.style, v);
    else if (k.startsWith('on') && typeof v === 'function') node.addEventListener(k.slice(2), v);
    else if (k === 'html') node.innerHTML = v;
    else node.setAttribute(k, v === true ? '' : v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return node;
}

export function clear(node) { while (node.firstChild) node.firstChild.remove(); return node; }

export function fmtDuration(s) {
  if (s === null || s === undefined || !isFinite(s)) return '–';
  s = Math.round(s);
  const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), sec = s % 60;
  return h ? `${h} h ${String(m).padStart(2, '0')} min` : m ? `${m} min ${String(sec).padStart(2, '0')} s` : `${sec} s`;
}

export function fmtBytes(b) {
  if (b === null || b === undefined) return '–';
  const units = ['B', 'kB', 'MB', 'GB', 'TB'];
  let i = 0;
  while (b >= 1000 && i < units.length - 1) { b /= 1000; i++; }
  return `${b < 10 && i ? b.toFixed(1) : Math.round(b)} ${units[i]}`;
}

export function fmtCount(n) {
  if (n === null || n === undefined) return '–';
  if (n >= 1e6) return `${(n / 1e6).toFixed(n >= 1e7 ? 0 : 1)} M`;
  if (n >= 1e4) return `${Math.round(n / 1e3)} k`;
  return String(n);
}

export function pctBar(p) {
  if (p === null || p === undefined) return el('span', { class: 'muted' }, '…');
  const cls = p >= 95 ? '' : p >= 80 ? 'warn' : 'bad';
  return el('div', { class: 'pct' }, el('div', { class: `bar ${cls}` }, el('span', { style: { width: `${Math.max(0, Math.min(100, p))}%` } })),
    el('b', {}, `${p.toFixed(p >= 99.95 || p < 10 ? 0 : 1)} %`));
}

export function stageChips(stages, running) {
  return el('span', { class: 'stages' }, Object.entries(stages || {}).map(([name, state]) =>
    el('span', { class: `stage ${running === name ? 'running' : state}`, title: `${name}: ${running === name ? 'running' : state}` }, name)));
}

export function kpi(label, value, cls = '', small = '') {
  return el('div', { class: `kpi ${cls}` }, el('div', { class: 'label' }, label), el('div', { class: 'value' }, value, small ? el('small', {}, ' ', small) : null));
}

export function validityClass(p) { return p === null || p === undefined ? '' : p >= 95 ? 'good' : p >= 80 ? 'warn' : 'bad'; }

export const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
