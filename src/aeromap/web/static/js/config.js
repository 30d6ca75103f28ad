// The processing configuration of a flight: a form per section, errors next to their field, presets.
import { getJSON, sendJSON, q } from './api.js';
import { el } from './ui.js';

function input(field, id) {
  const v = field.value;
  if (field.choices) {  // option values are JSON: strings and true/false come back as they were
    return el('select', { id, name: field.key, 'data-json': '1' }, field.choices.map((c) => el('option', { value: JSON.stringify(c), selected: c === v }, String(c))));
  }
  if (typeof v === 'boolean') return el('input', { type: 'checkbox', id, name: field.key, checked: v });
  if (typeof v === 'number') return el('input', { type: 'number', id, name: field.key, value: v, step: 'any' });
  return el('input', { type: 'text', id, name: field.key, value: v });
}

function readValue(node, original) {
  if (node.dataset.json) return JSON.parse(node.value);
  if (node.type === 'checkbox') return node.checked;
  if (typeof original === 'number') { const x = node.value.trim(); return x === '' ? x : Number(x); }
  return node.value;
}

export async function configCard(card, fid, preset = null) {
  card.replaceChildren(el('h2', {}, 'Configuration'), el('div', { class: 'muted' }, 'Loading…'));
  let view;
  try { view = await getJSON(`/api/flight/config?${q(preset ? { f: fid, preset } : { f: fid })}`); } catch (e) {
    card.replaceChildren(el('h2', {}, 'Configuration'), el('div', { class: 'banner bad' }, e.message)); return;
  }
  const fields = {};
  const form = el('form', { class: 'config', id: 'config-form', novalidate: true });
  const columns = el('div', { class: 'sections' });
  form.append(columns);
  for (const [section, list] of Object.entries(view.sections)) {
    columns.append(el('div', { class: 'section' }, el('h3', {}, `[${section}]`), list.map((f) => {
      const id = `cfg-${section}-${f.key}`;
      const node = input(f, id);
      const err = el('div', { class: 'err' });
      const row = el('div', { class: 'field', 'data-key': `${section}.${f.key}` },
        el('label', { for: id }, f.key, el('span', { class: 'src' }, f.source === 'default' ? '' : f.source.split('/').pop())), node,
        el('div', { class: 'help' }, f.help + (f.allowed && !f.choices ? ` (${f.allowed})` : '')), err);
      fields[`${section}.${f.key}`] = { node, row, err, original: f.value, section, key: f.key };
      return row;
    })));
  }
  const message = el('span', { class: 'muted', id: 'config-message' });
  const presetName = el('input', { type: 'text', placeholder: 'preset name', id: 'preset-name', style: { width: '160px' } });
  const presetList = el('select', { id: 'preset-list', 'aria-label': 'presets' }, el('option', { value: '' }, 'load a preset…'));
  getJSON('/api/presets').then((r) => r.presets.forEach((p) => presetList.append(el('option', { value: p, selected: p === preset }, p))));
  presetList.addEventListener('change', () => { if (presetList.value) configCard(card, fid, presetList.value); });

  const values = () => {
    const out = {};
    for (const f of Object.values(fields)) (out[f.section] ||= {})[f.key] = readValue(f.node, f.original);
    return out;
  };
  const showErrors = (errors) => {
    for (const [k, f] of Object.entries(fields)) { f.row.classList.toggle('invalid', k in errors); f.err.textContent = errors[k] || ''; }
    const other = Object.keys(errors).filter((k) => !(k in fields));
    message.className = Object.keys(errors).length ? 'error' : 'muted';
    message.textContent = other.length ? other.map((k) => errors[k]).join('; ') : Object.keys(errors).length ? 'Fix the fields in red.' : '';
  };
  const save = el('button', { class: 'primary', type: 'submit', id: 'config-save' }, 'Save for this flight');
  const savePreset = el('button', { type: 'button', id: 'preset-save' }, 'Save as preset');
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    const r = await sendJSON(`/api/flight/config?${q({ f: fid })}`, 'PUT', values());
    if (r.ok) { showErrors({}); message.textContent = `Saved to ${r.body.file.split('/').pop()}.`; } else showErrors(r.body.errors || { '': r.body.error });
  });
  savePreset.addEventListener('click', async () => {
    const name = presetName.value.trim();
    if (!name) { message.className = 'error'; message.textContent = 'Name the preset first.'; return; }
    const r = await sendJSON(`/api/presets/${encodeURIComponent(name)}`, 'PUT', values());
    if (r.ok) { showErrors({}); message.textContent = `Preset “${name}” saved.`; if (![...presetList.options].some((o) => o.value === name)) presetList.append(el('option', { value: name }, name)); }
    else showErrors(r.body.errors || { '': r.body.error });
  });
  form.append(el('div', { class: 'toolbar' }, save, el('span', { class: 'grow' }), presetList, presetName, savePreset), message);
  card.replaceChildren(el('h2', {}, 'Configuration', preset ? el('span', { class: 'tag' }, `preset ${preset} loaded, not saved yet`) : null),
    el('div', { class: 'muted', style: { marginBottom: '8px' } }, `Effective values; saving writes the changed ones to ${view.file.split('/').pop()} in the flight folder.`), form);
}
