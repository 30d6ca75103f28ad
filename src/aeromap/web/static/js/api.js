// Requests to the aeromap server; asks for the access token once when the server wants one.

let tokenPrompt = null;
const WRITE_HEADERS = { 'Content-Type': 'application/json', 'X-Aeromap': '1' };  // the server refuses writes without it

async function askToken() {
  if (tokenPrompt) return tokenPrompt;
  const dialog = document.getElementById('token-dialog');
  const input = document.getElementById('token-input');
  const error = document.getElementById('token-error');
  tokenPrompt = new Promise((resolve) => {
    const form = document.getElementById('token-form');
    form.onsubmit = async (ev) => {
      ev.preventDefault();
      const r = await fetch('/api/login', { method: 'POST', headers: WRITE_HEADERS, body: JSON.stringify({ token: input.value.trim() }) });
      if (r.ok) { dialog.close(); tokenPrompt = null; resolve(); } else { error.textContent = 'That is not the token this server printed.'; }
    };
    dialog.addEventListener('cancel', (ev) => ev.preventDefault());
    dialog.showModal();
    input.focus();
  });
  return tokenPrompt;
}

export async function request(url, options = {}) {
  for (;;) {
    const r = await fetch(url, { credentials: 'same-origin', ...options });
    if (r.status === 401) { await askToken(); continue; }
    return r;
  }
}

export async function getJSON(url) {
  const r = await request(url);
  const body = await r.json().catch(() => ({}));
  if (!r.ok && r.status !== 202) throw Object.assign(new Error(body.error || `${r.status} ${r.statusText}`), { status: r.status, body });
  return Object.assign(body, { _status: r.status });
}

export async function sendJSON(url, method, data) {
  const r = await request(url, { method, headers: WRITE_HEADERS, body: data === undefined ? undefined : JSON.stringify(data) });
  const body = await r.json().catch(() => ({}));
  return { ok: r.ok, status: r.status, body };
}

export async function getBinary(url) {
  const r = await request(url);
  if (!r.ok) throw new Error(`${r.status} ${url}`);
  return r.arrayBuffer();
}

export const q = (params) => new URLSearchParams(params).toString();
