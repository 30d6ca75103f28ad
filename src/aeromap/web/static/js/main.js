// The page's router: #/flights, #/flight/ID, #/cloud/ID?c=CLOUD[&compare=CLOUD2], #/live.
import { getJSON, request } from './api.js';
import { flightsPage } from './flights.js';
import { flightPage } from './flight.js';
import { cloudPage } from './cloudpage.js';
import { livePage } from './live.js';

const routes = [
  [/^#\/flights$/, () => flightsPage],
  [/^#\/flight\/(.+)$/, () => flightPage],
  [/^#\/cloud\/(.+)$/, () => cloudPage],
  [/^#\/live$/, () => livePage],
];

let teardown = null;

async function route() {
  const hash = location.hash || '#/flights';
  const [path, query] = hash.split('?');
  const params = new URLSearchParams(query || '');
  const main = document.getElementById('page');
  if (teardown) { try { teardown(); } catch (e) { console.error(e); } teardown = null; }
  main.className = '';
  main.replaceChildren();
  for (const a of document.querySelectorAll('[data-nav]')) a.classList.toggle('active', path.startsWith(`#/${a.dataset.nav}`) || (a.dataset.nav === 'flights' && /^#\/(flight|cloud)\//.test(path)));
  for (const [re, page] of routes) {
    const m = path.match(re);
    if (m) {
      try { teardown = await page()(main, m[1] ? decodeURIComponent(m[1]) : null, params); } catch (e) {
        console.error(e);
        main.innerHTML = '';
        main.append(Object.assign(document.createElement('div'), { className: 'banner bad', textContent: e.message }));
      }
      return;
    }
  }
  location.hash = '#/flights';
}

async function loadInfo() {
  let info = await getJSON('/api/info');
  if (info.token_required && !info.root) {  // not let in yet: the first API request asks for the token
    await request('/api/flights');
    info = await getJSON('/api/info');
  }
  document.getElementById('root-label').textContent = info.root || '';
  window.aeromapInfo = info;
}

window.addEventListener('hashchange', route);
loadInfo().catch(() => {}).finally(route);
