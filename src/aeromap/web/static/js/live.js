// Live: the recorder's status while it records (server-sent events, reconnecting by themselves).
import { el, fmtBytes, fmtDuration, kpi } from './ui.js';
import { trackMap } from './charts.js';

const R_EARTH = 6378137.0;

function pill(text, cls) { return el('span', { class: `pill ${cls}` }, text); }

function attitudeIndicator(canvas) {
  return (att) => {
    const r = canvas.getBoundingClientRect(), dpr = window.devicePixelRatio || 1;
    canvas.width = r.width * dpr; canvas.height = r.height * dpr;
    const g = canvas.getContext('2d'); g.setTransform(dpr, 0, 0, dpr, 0, 0);
    const w = r.width, R = w / 2 - 6, c = w / 2;
    g.clearRect(0, 0, w, w);
    g.save(); g.beginPath(); g.arc(c, c, R, 0, 2 * Math.PI); g.clip();
    const roll = att ? (att.roll * Math.PI) / 180 : 0, pitch = att ? att.pitch : 0, ppd = R / 35;  // pixels per degree of pitch
    g.translate(c, c); g.rotate(-roll); g.translate(0, pitch * ppd);
    g.fillStyle = att ? '#3d8fd1' : '#9aa5ae'; g.fillRect(-2 * w, -2 * w, 4 * w, 2 * w);
    g.fillStyle = att ? '#8a5a2b' : '#7d8790'; g.fillRect(-2 * w, 0, 4 * w, 2 * w);
    g.strokeStyle = '#fff'; g.lineWidth = 1.5; g.beginPath(); g.moveTo(-2 * w, 0); g.lineTo(2 * w, 0); g.stroke();
    g.font = '10px system-ui'; g.fillStyle = '#fff'; g.textAlign = 'left';
    for (let p = -30; p <= 30; p += 10) {
      if (!p) continue;
      const y = -p * ppd, half = p % 20 ? R * 0.18 : R * 0.3;
      g.beginPath(); g.moveTo(-half, y); g.lineTo(half, y); g.stroke(); g.fillText(`${p}`, half + 4, y + 3);
    }
    g.restore();
    g.save(); g.translate(c, c);  // roll scale and pointer
    g.strokeStyle = '#1c2630'; g.lineWidth = 2;
    for (const a of [-60, -45, -30, -20, -10, 0, 10, 20, 30, 45, 60]) {
      const t = ((a - 90) * Math.PI) / 180, l = a % 30 ? 7 : 12;
      g.beginPath(); g.moveTo(Math.cos(t) * R, Math.sin(t) * R); g.lineTo(Math.cos(t) * (R - l), Math.sin(t) * (R - l)); g.strokeStyle = '#fff'; g.stroke();
    }
    g.rotate(-roll); g.fillStyle = '#f5c26b'; g.beginPath(); g.moveTo(0, -R + 14); g.lineTo(-7, -R + 26); g.lineTo(7, -R + 26); g.closePath(); g.fill();
    g.restore();
    g.strokeStyle = '#f5c26b'; g.lineWidth = 4; g.lineCap = 'round';  // the aircraft
    g.beginPath(); g.moveTo(c - R * 0.5, c); g.lineTo(c - R * 0.16, c); g.lineTo(c - R * 0.08, c + 8); g.stroke();
    g.beginPath(); g.moveTo(c + R * 0.5, c); g.lineTo(c + R * 0.16, c); g.lineTo(c + R * 0.08, c + 8); g.stroke();
    g.fillStyle = '#f5c26b'; g.beginPath(); g.arc(c, c, 4, 0, 7); g.fill();
    g.strokeStyle = '#1c2630'; g.lineWidth = 3; g.beginPath(); g.arc(c, c, R, 0, 2 * Math.PI); g.stroke();
    if (!att) { g.fillStyle = '#fff'; g.font = '600 13px system-ui'; g.textAlign = 'center'; g.fillText('no attitude yet', c, c + R * 0.55); }
  };
}

export async function livePage(main) {
  const conn = el('div', { class: 'connection', id: 'live-connection' }, el('span', { class: 'dot' }), el('span', {}, 'Connecting…'));
  const kpis = el('div', { class: 'grid kpis', id: 'live-kpis' });
  const sensors = el('div', { class: 'card', id: 'live-sensors' }, el('h2', {}, 'Sensors'));
  const attCanvas = el('canvas', { class: 'attitude', id: 'attitude' });
  const attText = el('div', { class: 'muted', style: { textAlign: 'center', marginTop: '8px', fontVariantNumeric: 'tabular-nums' } }, '–');
  const mapCanvas = el('canvas', { class: 'trackmap', id: 'live-map' });
  const log = el('div', { class: 'log', id: 'live-log' });
  main.append(el('h1', {}, 'Live'), el('div', { class: 'subtitle' }, 'The recorder, as it records: rates, time lock, GNSS solution, IMU filter, disk, attitude and position.'),
    conn, kpis,
    el('div', { class: 'live-grid' }, sensors, el('div', { class: 'card' }, el('h2', {}, 'Attitude (IMU filter)'), attCanvas, attText),
      el('div', { class: 'card' }, el('h2', {}, 'Position (local metres from the first fix)'), mapCanvas)),
    el('div', { style: { height: '16px' } }), el('div', { class: 'card' }, el('h2', {}, 'Session log'), log));
  const drawAttitude = attitudeIndicator(attCanvas);
  const map = trackMap(mapCanvas);
  drawAttitude(null); map.draw({ note: 'no GNSS fix yet' });
  let lastSeq = null, updates = 0;

  function render(s) {
    updates++;
    main.dataset.updates = String(updates);
    const st = s.status;
    conn.replaceChildren(el('span', { class: `dot ${s.connected ? 'on' : 'off'}` }),
      s.connected ? el('span', {}, el('b', {}, st.stopped ? 'Recording stopped' : 'Recording'), ` → ${st.folder}`)
        : el('span', {}, el('b', {}, s.configured ? 'Waiting for the recorder' : 'No recorder configured'),
          el('span', { class: 'muted' }, s.configured ? ` at ${s.status_url} (${s.error || 'no answer'}); reconnecting by itself` : ' — start `aeromap serve --status-port PORT` beside `aeromap record --status-port PORT`')));
    conn.dataset.connected = String(s.connected);
    if (!st) return;
    const li = st.sensors.lidar || {}, imu = st.sensors.imu, gnss = st.sensors.gnss;
    kpis.replaceChildren(
      kpi('Recording', fmtDuration(st.recording_s)),
      kpi('Disk free', fmtBytes(st.disk_free_bytes), st.disk_free_bytes < 2e9 ? 'bad' : st.disk_free_bytes < 1e10 ? 'warn' : 'good'),
      kpi('Lidar', `${li.packets_last_s ?? 0}`, li.packets_last_s > 0 ? 'good' : 'bad', 'packets/s'),
      kpi('IMU', imu ? fmtBytes(imu.bytes_last_s) : '–', imu?.bytes_last_s > 0 ? 'good' : 'bad', '/s'),
      kpi('GNSS', gnss?.solution || '–', gnss?.solution && gnss.solution !== 'NONE' ? 'good' : 'warn'));
    const pps = li.pps;
    const rows = [el('h2', {}, 'Sensors'),
      el('div', { class: 'sensor', 'data-sensor': 'lidar' }, el('div', {}, el('div', { class: 'name' }, 'Lidar'),
        el('div', { class: 'detail' }, pps === null || pps === undefined ? pill('no position packet', 'warn') : pill(`PPS ${pps}`, pps === 'locked' ? 'good' : 'bad'), ' ',
          li.gprmc_valid === null || li.gprmc_valid === undefined ? '' : pill(li.gprmc_valid ? 'GPRMC valid' : 'GPRMC invalid', li.gprmc_valid ? 'good' : 'bad')),
        el('div', { class: 'detail' }, `${li.packets_total ?? 0} packets · ${fmtBytes(li.bytes_total)} · ${li.errors ?? 0} errors`)),
        el('div', { class: 'rate' }, `${li.packets_last_s ?? 0}`, el('div', { class: 'detail' }, 'packets/s')))];
    for (const [name, x, key, label] of [['imu', imu, 'filter_state', 'filter'], ['gnss', gnss, 'solution', 'solution']]) {
      if (!x) continue;
      const good = name === 'imu' ? x[key] === 'running_valid' : x[key] && x[key] !== 'NONE';
      rows.push(el('div', { class: 'sensor', 'data-sensor': name }, el('div', {}, el('div', { class: 'name' }, name.toUpperCase()),
        el('div', { class: 'detail' }, pill(x.connected ? 'connected' : 'disconnected', x.connected ? 'good' : 'bad'), ' ', x[key] ? pill(`${label} ${x[key].replace('_', ' ')}`, good ? 'good' : 'warn') : pill(`no ${label} yet`, 'idle')),
        el('div', { class: 'detail' }, `${fmtBytes(x.bytes_total)} · ${x.errors} errors · ${x.gaps} gaps`)),
        el('div', { class: 'rate' }, fmtBytes(x.bytes_last_s), el('div', { class: 'detail' }, 'per second'))));
    }
    sensors.replaceChildren(...rows);
    const att = imu?.attitude_deg;
    drawAttitude(att || null);
    attText.textContent = att ? `roll ${att.roll.toFixed(1)}°  ·  pitch ${att.pitch.toFixed(1)}°  ·  yaw ${((att.yaw + 360) % 360).toFixed(1)}°` : 'no attitude in the IMU stream yet';
    const trail = s.trail || [];
    if (trail.length) {
      const [lat0, lon0] = trail[0], k = Math.PI / 180;
      const e = trail.map((p) => (p[1] - lon0) * k * R_EARTH * Math.cos(lat0 * k)), n = trail.map((p) => (p[0] - lat0) * k * R_EARTH);
      const last = trail[trail.length - 1];
      map.draw({ e, n, marker: { e: e[e.length - 1], n: n[n.length - 1], yawDeg: att ? att.yaw : 0 }, note: `${last[0].toFixed(6)}°, ${last[1].toFixed(6)}°, ${last[2]?.toFixed(1) ?? '–'} m` });
    }
    const atBottom = log.scrollHeight - log.scrollTop - log.clientHeight < 30;
    log.replaceChildren(...(s.log || []).map((line) => el('div', { class: /disappeared|no packet|disk full|NACK|error/i.test(line) ? 'warn' : '' }, line)));
    if (atBottom) log.scrollTop = log.scrollHeight;
  }

  const source = new EventSource('/api/live/events');
  source.onmessage = (ev) => { const s = JSON.parse(ev.data); if (s.seq !== lastSeq) { lastSeq = s.seq; render(s); } };
  source.onerror = () => { conn.replaceChildren(el('span', { class: 'dot off' }), el('span', {}, el('b', {}, 'Lost the aeromap server'), el('span', { class: 'muted' }, '; reconnecting by itself'))); conn.dataset.connected = 'false'; };
  return () => source.close();
}
