// Flight: summary, processing with live progress, configuration and presets, charts, downloads.
import { getJSON, sendJSON, q } from './api.js';
import { el, clear, fmtBytes, fmtCount, fmtDuration, kpi, validityClass, sleep } from './ui.js';
import { chartCard, timeChart, trackMap, validityTimeline, PALETTE } from './charts.js';
import { configCard } from './config.js';

const STAGE_TEXT = { done: 'done', missing: 'not made yet', running: 'running', stale: 'out of date' };

export async function flightPage(main, fid) {
  let alive = true;
  const cleanups = [];
  const info = await getJSON(`/api/flight?${q({ f: fid })}`);
  const stats = info.stats;
  const lidar = stats?.sensors?.lidar;
  const epochsBox = el('span');

  main.append(...[
    el('div', { class: 'crumbs' }, el('a', { href: '#/flights' }, 'Flights'), ' / ', fid),
    el('h1', {}, info.name, info.simulated ? el('span', { class: 'tag' }, 'simulated') : null),
    el('div', { class: 'subtitle' }, [info.date && info.date.replace('T', ' ').replace('Z', ' UTC'), info.rig && `rig ${info.rig}`, info.id].filter(Boolean).join(' · ')),
    info.stats_error ? el('div', { class: 'banner bad' }, `The raw files could not be read: ${info.stats_error}`) : null,
    el('div', { class: 'grid kpis' },
      kpi('Duration', fmtDuration(info.duration_s)),
      kpi('All sensors valid', info.all_valid_pct !== undefined ? `${info.all_valid_pct.toFixed(1)} %` : '–', validityClass(info.all_valid_pct)),
      kpi('IMU + GNSS valid', info.trajectory_valid_pct !== undefined ? `${info.trajectory_valid_pct.toFixed(1)} %` : '–', validityClass(info.trajectory_valid_pct)),
      kpi('Lidar PPS locked', lidar && !lidar.missing ? `${(100 * lidar.pps_locked_fraction).toFixed(0)} %` : '–', lidar ? validityClass(100 * lidar.pps_locked_fraction) : ''),
      kpi('GNSS epochs', stats?.sensors?.gnss?.records ?? '–', '', epochsBox),
      kpi('Cloud points', info.clouds?.length ? fmtCount(Math.max(...info.clouds.map((c) => c.summary?.points_out || 0))) : '–'))].filter(Boolean));

  const processCard = el('div', { class: 'card', id: 'processing' });
  const downloads = el('div', { class: 'card downloads', id: 'downloads' });
  const config = el('div', { class: 'card', id: 'config' });
  main.append(el('div', { class: 'grid two' }, processCard, el('div', { class: 'grid' }, downloads)), el('div', { style: { height: '16px' } }));
  const chartsGrid = el('div', { class: 'grid two', id: 'charts' });
  main.append(chartsGrid, el('div', { style: { height: '16px' } }), config);

  // ---------------------------------------------------------------- processing
  const stageBoxes = {};
  const fromStage = el('select', { id: 'from-stage', 'aria-label': 'reprocess from stage' }, el('option', { value: '' }, 'what is out of date'),
    (window.aeromapInfo?.capabilities?.stages || ['tables', 'trajectory', 'cloud', 'report']).map((s) => el('option', { value: s }, `from ${s}`)));
  const button = el('button', { class: 'primary', id: 'process-button' }, 'Process');
  const status = el('div', { class: 'muted', id: 'process-status' });
  const log = el('div', { class: 'progress-log' });
  const pipeline = el('div', { class: 'pipeline' }, Object.entries(info.stages).map(([name, state]) => {
    const bar = el('span', { style: { width: state === 'done' ? '100%' : '0%' } });
    const stateText = el('div', { class: 'state' }, STAGE_TEXT[state] || state);
    const box = el('div', { class: `step ${state}`, 'data-stage': name }, el('div', { class: 'name' }, name), stateText, el('div', { class: 'bar' }, bar));
    stageBoxes[name] = { box, bar, stateText };
    return box;
  }));
  processCard.append(el('h2', {}, 'Processing'), pipeline, el('div', { class: 'toolbar' }, button, fromStage, el('span', { class: 'grow' }), status), log);

  function showJob(job) {
    if (!job) return;
    const running = job.state === 'running' || job.state === 'queued';
    button.disabled = running;
    button.textContent = running ? 'Processing…' : 'Process';
    for (const [name, s] of Object.entries(stageBoxes)) {
      const f = job.stages[name];
      if (f === undefined) continue;
      const current = running && job.stage === name;
      s.box.className = `step ${current ? 'running' : f >= 1 ? 'done' : ''}`;
      s.bar.style.width = `${Math.round(100 * f)}%`;
      s.stateText.textContent = current ? `${Math.round(100 * f)} %` : f >= 1 ? 'done' : s.stateText.textContent;
    }
    const overall = job.overall !== null && job.overall !== undefined ? ` · ${Math.round(100 * job.overall)} % of the run` : '';
    status.textContent = job.state === 'failed' ? '' : running ? `${job.stage || 'starting'}${overall} · ${fmtDuration(job.elapsed_s)}` : job.state === 'done' ? `finished in ${fmtDuration(job.elapsed_s)}` : '';
    status.dataset.state = job.state;
    log.replaceChildren(...job.events.slice(-10).map((e) => el('div', {}, `${e[0].toFixed(1).padStart(6)} s  ${e[1] || ''}  ${e[2]}`)));
    log.scrollTop = log.scrollHeight;
    if (job.state === 'failed') log.prepend(el('div', { class: 'banner bad' }, job.error));
  }

  const reload = () => window.dispatchEvent(new HashChangeEvent('hashchange'));  // the router draws the page again

  async function follow(job) {
    showJob(job);
    const wasRunning = job.state === 'running' || job.state === 'queued';
    while (alive && (job.state === 'running' || job.state === 'queued')) {
      await sleep(600);
      if (!alive) return;
      job = await getJSON(`/api/job?${q({ id: job.id })}`);
      showJob(job);
    }
    if (alive && wasRunning && job.state === 'done') reload();  // new products, charts and clouds
  }

  button.addEventListener('click', async () => {
    button.disabled = true;
    const params = { f: fid };
    if (fromStage.value) params.from_stage = fromStage.value;
    const r = await sendJSON(`/api/flight/process?${q(params)}`, 'POST');
    if (!r.ok) { button.disabled = false; status.textContent = r.body.error || 'could not start'; return; }
    follow(r.body.job);
  });
  if (info.job) follow(info.job);

  // ---------------------------------------------------------------- downloads and clouds
  const productLinks = info.products.map((p) => el('a', { href: p.url, download: p.name }, p.name, el('span', {}, fmtBytes(p.bytes))));
  const cloudRows = info.clouds.map((c) => el('div', { class: 'toolbar', style: { margin: '6px 0' } },
    el('a', { class: 'button small primary', href: `#/cloud/${encodeURIComponent(fid)}?${q({ c: c.name })}`, 'data-cloud': c.name }, 'View in 3D'),
    el('span', {}, c.name), el('span', { class: 'muted' }, c.summary ? `${fmtCount(c.summary.points_out)} points · ${c.summary.crs || ''}` : fmtBytes(c.bytes))));
  const names = info.clouds.map((c) => c.name);
  const filtered = names.find((n) => n !== 'cloud_raw.laz' && n !== 'cloud_truth.laz');
  let compare = null;
  if (filtered && names.includes('cloud_raw.laz')) {
    compare = el('a', { class: 'button small', id: 'compare-link', href: `#/cloud/${encodeURIComponent(fid)}?${q({ c: 'cloud_raw.laz', compare: filtered })}` }, 'Raw vs filtered side by side');
  } else if (filtered) {
    compare = el('button', { class: 'small', id: 'compare-build' }, 'Build the raw-trajectory cloud to compare');
    compare.addEventListener('click', async () => {
      compare.disabled = true; compare.textContent = 'Building the raw cloud…';
      const r = await sendJSON(`/api/flight/cloud?${q({ f: fid, trajectory: 'raw' })}`, 'POST');
      let job = r.body.job;
      while (alive && job && (job.state === 'running' || job.state === 'queued')) { await sleep(800); job = await getJSON(`/api/job?${q({ id: job.id })}`); }
      if (alive) { if (job?.state === 'failed') { compare.textContent = job.error; } else reload(); }
    });
  }
  const report = info.products.find((p) => p.name === 'report.html');
  downloads.append(el('div', {}, report ? el('div', { class: 'toolbar' }, el('a', { class: 'button small', href: report.url, target: '_blank', id: 'report-link' }, 'Open the processing report'),
    el('span', { class: 'muted' }, 'products/report.html')) : null, el('h2', {}, 'Point clouds'), cloudRows.length ? cloudRows : el('div', { class: 'muted' }, 'No cloud yet: process the flight.'),
    compare ? el('div', { style: { marginTop: '8px' } }, compare) : null,
    el('h2', { style: { marginTop: '18px' } }, 'Downloads'), productLinks.length ? productLinks : el('div', { class: 'muted' }, 'No product yet.')));

  // ---------------------------------------------------------------- charts
  const charts = await getJSON(`/api/flight/charts?${q({ f: fid })}`);
  const tr = charts.trajectory, ep = charts.epochs;
  if (ep) epochsBox.textContent = `${ep.rejected} rejected`;
  if (tr) {
    const track = chartCard('Track', `${tr.name} · local metres east/north`);
    const canvas = el('canvas', { class: 'trackmap' });
    track.body.append(canvas);
    chartsGrid.append(track.card);
    const map = trackMap(canvas);
    const redraw = () => map.draw({ e: tr.e, n: tr.n });
    requestAnimationFrame(redraw);
    const ro = new ResizeObserver(redraw); ro.observe(canvas); cleanups.push(() => ro.disconnect());
    const alt = chartCard('Altitude', 'ellipsoidal height (m)');
    chartsGrid.append(alt.card);
    cleanups.push(timeChart(alt.body, tr.t, [{ label: 'h (m)', values: tr.h, color: PALETTE[0] }], { yLabel: 'm', height: 270 }).destroy);
    const att = chartCard('Attitude', 'roll, pitch, yaw (deg)');
    chartsGrid.append(att.card);
    cleanups.push(timeChart(att.body, tr.t, [{ label: 'roll', values: tr.roll }, { label: 'pitch', values: tr.pitch }, { label: 'yaw', values: tr.yaw }], { yLabel: 'deg' }).destroy);
  }
  if (ep) {
    const res = chartCard('GNSS residuals', 'innovation per epoch (m)');
    chartsGrid.append(res.card);
    cleanups.push(timeChart(res.body, ep.t, [{ label: 'north', values: ep.innov_n }, { label: 'east', values: ep.innov_e }, { label: 'down', values: ep.innov_d }], { yLabel: 'm' }).destroy);
    const nis = chartCard('NIS', `${ep.rejected} of ${ep.epochs} epochs rejected`);
    chartsGrid.append(nis.card);
    const ok = ep.nis.map((v, i) => (ep.rejected_mask[i] ? null : v)), bad = ep.nis.map((v, i) => (ep.rejected_mask[i] ? v : null));
    cleanups.push(timeChart(nis.body, ep.t, [{ label: 'accepted', values: ok, color: PALETTE[2], points: true, size: 4 }, { label: 'rejected', values: bad, color: '#c0392b', points: true, size: 7 }], { yLabel: 'NIS' }).destroy);
  }
  if (charts.validity) {
    const v = chartCard('Valid data', 'per sensor, and all three together');
    const canvas = el('canvas', { style: { width: '100%', height: '170px', display: 'block' } });
    v.body.append(canvas); v.body.style.minHeight = '0';
    chartsGrid.append(v.card);
    requestAnimationFrame(() => cleanups.push(validityTimeline(canvas, charts.validity).destroy));
  }
  if (!tr) chartsGrid.append(el('div', { class: 'card muted' }, 'The trajectory charts appear once the flight is processed.'));

  // ---------------------------------------------------------------- configuration
  configCard(config, fid);
  return () => { alive = false; cleanups.forEach((c) => c()); };
}
