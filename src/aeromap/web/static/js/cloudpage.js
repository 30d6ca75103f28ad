// Cloud viewer page: one cloud, or two side by side (raw vs filtered) with one shared camera.
import { getJSON, q } from './api.js';
import { el, fmtCount, sleep } from './ui.js';
import { CloudView, RAMP_CSS, THREE } from './viewer.js';
import { OrbitControls } from '../vendor/three.min.js';

const BUDGETS = [250_000, 500_000, 1_000_000, 2_000_000, 4_000_000, 8_000_000];
const MOTION_FRAME_MS = 1000 / 40;  // aim for 40 frames/s while the camera moves
const MIN_MOTION_BUDGET = 3_000;

async function tileIndex(fid, cloud, onWait) {
  for (;;) {
    const meta = await getJSON(`/api/flight/tiles?${q({ f: fid, cloud })}`);
    if (meta._status !== 202) return meta;
    const job = meta.job;
    if (job.state === 'failed') throw new Error(job.error);
    onWait(job);
    await sleep(400);
  }
}

function label(name) {
  const m = name.match(/^cloud_(.+)\.la[sz]$/);
  const which = m ? m[1] : name;
  return which === 'raw' ? `${name} · raw GNSS + IMU attitude` : `${name} · ${which === 'ins' ? 'filtered (INS + RTS smoother)' : which}`;
}

export async function cloudPage(main, fid, params) {
  main.className = 'full';
  const names = [params.get('c'), params.get('compare')].filter(Boolean);
  const mode = el('select', { id: 'color-mode', 'aria-label': 'colour by' }, [['height', 'Height'], ['intensity', 'Intensity'], ['gps_time', 'GPS time'], ['line', 'Flight line']].map(([v, t]) => el('option', { value: v }, t)));
  const size = el('input', { type: 'range', min: '0.5', max: '4', step: '0.1', value: '1.6', id: 'point-size' });
  const budget = el('select', { id: 'budget' }, BUDGETS.map((b) => el('option', { value: b, selected: b === 1_000_000 }, `${fmtCount(b)} points`)));
  const home = el('button', { class: 'small' }, 'Reset view');
  const stats = el('span', { class: 'stats', id: 'viewer-stats' }, '');
  const viewports = el('div', { class: 'viewports' });
  main.append(el('div', { class: 'viewer-shell' },
    el('div', { class: 'viewer-bar' }, el('a', { href: `#/flight/${encodeURIComponent(fid)}` }, `← ${fid}`),
      el('label', {}, 'Colour', mode), el('label', {}, 'Point size', size), el('label', {}, 'Budget', budget), home, stats),
    viewports));

  const boxes = names.map((name) => {
    const busy = el('div', { class: 'busy' }, 'Preparing tiles…');
    const legend = el('div', { class: 'legend' });
    const box = el('div', { class: 'viewport', 'data-cloud': name }, el('div', { class: 'label' }, label(name)), legend, busy);
    viewports.append(box);
    return { name, box, busy, legend };
  });
  const metas = [];
  for (const b of boxes) {
    metas.push(await tileIndex(fid, b.name, (job) => { b.busy.textContent = `Cutting ${b.name} into tiles… ${Math.round(100 * job.fraction)} %`; }));
    b.busy.textContent = '';
  }
  const reference = metas[0];
  const views = boxes.map((b, i) => {
    const meta = metas[i];
    const shifted = { ...meta, centre: reference.centre, ranges: reference.ranges };
    return new CloudView(b.box, { flight: fid, cloud: b.name, meta: shifted, budget: Number(budget.value) / boxes.length });
  });
  const camera = views[0].camera;
  views.forEach((v) => { v.camera = camera; });
  const lookAt = views[0].home();
  const controls = views.map((v) => {
    const c = new OrbitControls(camera, v.renderer.domElement);
    c.enableDamping = false; c.screenSpacePanning = true; c.zoomToCursor = true; c.maxDistance = reference.side * 6;
    c.target.copy(lookAt); c.update();
    c.addEventListener('change', () => { controls.forEach((o) => { if (o !== c) o.target.copy(c.target); }); views.forEach((w) => { w.needsUpdate = true; }); });
    return c;
  });

  const legendFor = (m) => {
    const r = reference.ranges;
    if (m === 'line') return el('div', {}, 'Flight line (grey: turns)', el('div', { class: 'ramp', style: { background: 'linear-gradient(90deg,#e0534a,#4ad06b,#4a7be0,#d0c24a,#b34ad0)' } }),
      el('div', { class: 'ends' }, el('span', {}, `${r.line[0]}`), el('span', {}, `${r.line[1]}`)));
    const [lo, hi, unit, title] = m === 'height' ? [r.z[0], r.z[1], ' m', 'Height'] : m === 'intensity' ? [r.intensity[0], r.intensity[1], '', 'Intensity'] : [r.gps_time[0], r.gps_time[1], ' s', 'GPS time since start'];
    return el('div', {}, title, el('div', { class: 'ramp', style: { background: m === 'intensity' ? 'linear-gradient(90deg,#141414,#fff)' : RAMP_CSS } }),
      el('div', { class: 'ends' }, el('span', {}, `${lo.toFixed(1)}${unit}`), el('span', {}, `${hi.toFixed(1)}${unit}`)));
  };
  const applyMode = () => { views.forEach((v) => v.setMode(mode.value)); boxes.forEach((b) => b.legend.replaceChildren(legendFor(mode.value))); };
  mode.addEventListener('change', applyMode);
  size.addEventListener('input', () => views.forEach((v) => v.setPointSize(Number(size.value))));
  budget.addEventListener('change', () => { motionBudget = Number(budget.value); setBudgets(motionBudget); });
  home.addEventListener('click', () => { const t = views[0].home(); controls.forEach((c) => { c.target.copy(t); c.update(); }); });
  applyMode();

  // While the camera moves, the budget follows the frame time (a slow renderer draws fewer points
  // and stays fluid); once it rests, the whole budget is drawn.
  let running = true, frames = 0, lastStats = performance.now(), fps = 0, orbit = null;
  let lastMove = -1e9, lastFrame = null, frameMs = 16, moving = false;
  let motionBudget = Number(budget.value);
  controls.forEach((c) => c.addEventListener('change', () => { lastMove = performance.now(); }));
  const setBudgets = (b) => views.forEach((v) => { if (v.budget !== Math.round(b / views.length)) v.setBudget(Math.round(b / views.length)); });
  const loop = (now) => {
    if (!running) return;
    if (orbit) { orbit(now); lastMove = now; }
    const wasMoving = moving;
    moving = now - lastMove < 250;
    if (moving && !wasMoving) {  // from what is drawn now, not from the budget
      motionBudget = Math.max(MIN_MOTION_BUDGET, Math.min(motionBudget, views.reduce((n, v) => n + v.visiblePoints, 0)));
    }
    if (moving && wasMoving && lastFrame !== null) {
      frameMs = 0.7 * frameMs + 0.3 * (now - lastFrame);
      const ratio = MOTION_FRAME_MS / frameMs;
      if (ratio < 1 && motionBudget <= MIN_MOTION_BUDGET) views.forEach((v) => v.setResolution(0.5));  // still slow: fewer pixels
      if (ratio < 1) motionBudget = Math.max(MIN_MOTION_BUDGET, motionBudget * Math.max(0.25, ratio));
      else if (ratio > 1.3) motionBudget = Math.min(Number(budget.value), motionBudget * 1.05);
      setBudgets(motionBudget);
    } else if (!moving && wasMoving) { setBudgets(Number(budget.value)); views.forEach((v) => v.setResolution(1)); }
    lastFrame = now;
    const busy = moving || views.some((v) => v.needsUpdate || v.loading || v.pending);
    if (busy) for (const v of views) v.render();
    frames++;
    if (now - lastStats > 500) {
      fps = (1000 * frames) / (now - lastStats); frames = 0; lastStats = now;
      const shown = views.reduce((s, v) => s + v.visiblePoints, 0), total = metas.reduce((s, m) => s + m.points, 0);
      const loading = views.reduce((s, v) => s + v.loading, 0);
      stats.textContent = `${fmtCount(shown)} of ${fmtCount(total)} points · ${fps.toFixed(0)} fps${loading ? ' · loading' : ''}`;
    }
    requestAnimationFrame(loop);
  };
  requestAnimationFrame(loop);

  // For tests and benchmarks: wait until every wanted tile is drawn; orbit and count frames.
  window.aeromapViewer = {
    views, metas,
    async settled(timeoutMs = 20000) {
      const end = performance.now() + timeoutMs;
      while (performance.now() < end) {
        const resting = !orbit && performance.now() - lastMove > 400 && !views.some((v) => v.needsUpdate);
        if (resting && views.every((v) => !v.loading && !v.pending && v.visiblePoints > 0)) return true;
        await sleep(100);
      }
      return false;
    },
    // Orbit the camera once around the target in 4 s; count frames and points after `warmup` s.
    measureOrbit(seconds = 2, warmup = 1) {
      return new Promise((resolve) => {
        const start = performance.now(), target = controls[0].target.clone();
        const offset = camera.position.clone().sub(target);
        let n = 0, minPoints = Infinity, sumPoints = 0, t0 = null;
        orbit = (now) => {
          const a = ((now - start) / 4000) * 2 * Math.PI;
          const p = offset.clone().applyAxisAngle(new THREE.Vector3(0, 0, 1), a);
          camera.position.copy(target).add(p); camera.lookAt(target);
          views.forEach((v) => { v.needsUpdate = true; });
          if (now - start < warmup * 1000) return;
          if (t0 === null) { t0 = now; return; }
          n++;
          const drawn = views.reduce((s, v) => s + v.visiblePoints, 0);
          minPoints = Math.min(minPoints, drawn); sumPoints += drawn;
          if (now - t0 >= seconds * 1000) {
            orbit = null;
            resolve({ fps: (1000 * n) / (now - t0), frames: n, min_points_drawn: minPoints, mean_points_drawn: Math.round(sumPoints / n), motion_budget: Math.round(motionBudget) });
          }
        };
      });
    },
    pixelStats: () => views.map((v) => v.pixelStats()),
  };
  return () => { running = false; controls.forEach((c) => c.dispose()); views.forEach((v) => v.dispose()); delete window.aeromapViewer; };
}
