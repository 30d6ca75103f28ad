// Flights: every flight under the root, searchable and sortable.
import { getJSON } from './api.js';
import { el, fmtDuration, pctBar, stageChips, sleep } from './ui.js';

const COLUMNS = [
  { key: 'name', label: 'Flight', value: (f) => f.id },
  { key: 'date', label: 'Date', value: (f) => f.date || '' },
  { key: 'duration_s', label: 'Duration', num: true, value: (f) => f.duration_s ?? -1 },
  { key: 'all_valid_pct', label: 'All sensors valid', value: (f) => f.all_valid_pct ?? -1 },
  { key: 'trajectory_valid_pct', label: 'IMU + GNSS valid', value: (f) => f.trajectory_valid_pct ?? -1 },
  { key: 'stages', label: 'Processing', value: (f) => Object.values(f.stages || {}).filter((s) => s === 'done').length },
  { key: 'products', label: 'Products', value: (f) => (f.products || []).length },
];

export async function flightsPage(main) {
  let sortKey = 'date', asc = false, data = null, alive = true;
  const search = el('input', { type: 'search', placeholder: 'Search flights, dates, rigs…', 'aria-label': 'search', id: 'flight-search' });
  const count = el('span', { class: 'muted' });
  const table = el('table', { class: 'list', id: 'flights-table' });
  main.append(
    el('h1', {}, 'Flights'),
    el('div', { class: 'subtitle' }, 'Every recording under the served folder: how much of it is usable, and what has been made from it.'),
    el('div', { class: 'toolbar' }, search, el('span', { class: 'grow' }), count),
    table);

  function render() {
    const needle = search.value.trim().toLowerCase();
    let rows = data.flights.filter((f) => !needle || [f.id, f.date, f.rig, f.simulated ? 'simulated' : 'recorded'].join(' ').toLowerCase().includes(needle));
    const col = COLUMNS.find((c) => c.key === sortKey);
    rows.sort((a, b) => { const x = col.value(a), y = col.value(b); return (x < y ? -1 : x > y ? 1 : 0) * (asc ? 1 : -1); });
    const hours = data.flights.reduce((t, f) => t + (f.duration_s || 0), 0);
    const processed = data.flights.filter((f) => Object.values(f.stages || {}).every((st) => st === 'done')).length;
    count.textContent = `${rows.length} of ${data.flights.length} flights · ${fmtDuration(hours)} recorded · ${processed} fully processed`;
    const running = Object.fromEntries((data.jobs || []).filter((j) => j.kind === 'process').map((j) => [j.flight, j.stage]));
    table.replaceChildren(
      el('thead', {}, el('tr', {}, COLUMNS.map((c) => el('th', {
        class: `${c.num ? 'num' : ''} ${c.key === sortKey ? 'sorted' + (asc ? ' asc' : '') : ''}`, 'data-key': c.key,
        onclick: () => { asc = sortKey === c.key ? !asc : c.key === 'name'; sortKey = c.key; render(); },
      }, c.label)))),
      el('tbody', {}, rows.length ? rows.map((f) => el('tr', { 'data-flight': f.id },
        el('td', {}, el('a', { class: 'flightname', href: `#/flight/${encodeURIComponent(f.id)}` },
          f.id.includes('/') ? el('span', { class: 'muted' }, f.id.slice(0, f.id.lastIndexOf('/') + 1)) : null, f.name),
          f.simulated ? el('span', { class: 'tag' }, 'simulated') : null, f.rig ? el('div', { class: 'muted' }, `rig ${f.rig}`) : null),
        el('td', {}, f.date ? f.date.replace('T', ' ').replace('Z', ' UTC') : '–'),
        el('td', { class: 'num' }, f.stats_pending ? el('span', { class: 'muted' }, 'reading…') : fmtDuration(f.duration_s)),
        el('td', {}, f.stats_error ? el('span', { class: 'error', title: f.stats_error }, 'unreadable') : pctBar(f.all_valid_pct)),
        el('td', {}, f.stats_error ? '' : pctBar(f.trajectory_valid_pct)),
        el('td', {}, stageChips(f.stages, running[f.id])),
        el('td', {}, (f.products || []).filter((p) => /\.(laz|las|parquet|html)$/.test(p.name) && !p.name.includes('.gnss.')).slice(0, 4)
          .map((p) => el('a', { href: p.url, class: 'tag', download: p.name, title: p.name }, p.name.replace(/\.(parquet|laz|las|html)$/, '')))),
      )) : el('tr', {}, el('td', { colspan: COLUMNS.length, class: 'muted pad' }, data.flights.length ? 'No flight matches.' : 'No flight folder under this root yet.'))));
  }

  search.addEventListener('input', render);
  data = await getJSON('/api/flights');
  render();
  (async () => {  // refresh while stats are being read or flights processed
    while (alive && (data.flights.some((f) => f.stats_pending) || (data.jobs || []).length)) {
      await sleep(1500);
      if (!alive) return;
      data = await getJSON('/api/flights');
      if (alive) render();
    }
  })();
  return () => { alive = false; };
}
