// A point-cloud view (three.js, WebGL) over the server's tiles, with levels of detail.
//
// Every frame the octree is walked from the root, nearest-looking nodes first (priority: the
// node's projected size in pixels); a node is drawn when it is in the view and the point budget
// allows, and its children are considered when it covers more than MIN_NODE_PX. Parents and
// children hold disjoint points, so drawing both fills in detail. Missing nodes are fetched a
// few at a time, most important first; the least recently drawn are dropped past the cache size.
import * as THREE from '../vendor/three.min.js';
import { getBinary, q } from './api.js';

const MIN_NODE_PX = 90;
const MAX_LOADING = 4;
export const COLOR_MODES = { height: 0, intensity: 1, gps_time: 2, line: 3 };
export const RAMP_CSS = 'linear-gradient(90deg, #30123b, #4662d7, #36aaf9, #1ae4b6, #72fe5e, #c8ef34, #faba39, #f66b19, #ca2a04, #7a0403)';

const VERTEX = `
precision highp float;
uniform mat4 modelMatrix, modelViewMatrix, projectionMatrix;
uniform int uMode;
uniform vec2 uZRange, uIRange, uTRange;
uniform float uCentreZ, uSpacing, uSize, uScreenScale;
in vec3 position;
in float intensity, gpsTime, line;
out vec3 vColor;
vec3 turbo(float x) {  // Google's Turbo colour map, polynomial fit
  x = clamp(x, 0.0, 1.0);
  vec4 v4 = vec4(1.0, x, x * x, x * x * x);
  vec2 v2 = v4.zw * v4.z;
  return vec3(dot(v4, vec4(0.13572138, 4.61539260, -42.66032258, 132.13108234)) + dot(v2, vec2(-152.94239396, 59.28637943)),
              dot(v4, vec4(0.09140261, 2.19418839, 4.84296658, -14.18503333)) + dot(v2, vec2(4.27729857, 2.82956604)),
              dot(v4, vec4(0.10667330, 12.64194608, -60.58204836, 110.36276771)) + dot(v2, vec2(-89.90310912, 27.34824973)));
}
vec3 lineColor(float id) {
  if (id < 0.5) return vec3(0.62, 0.66, 0.70);  // turns, not a flight line
  float h = fract(id * 0.61803398875);
  vec3 k = clamp(abs(mod(h * 6.0 + vec3(0.0, 4.0, 2.0), 6.0) - 3.0) - 1.0, 0.0, 1.0);
  return mix(vec3(0.35), k, 0.85);
}
void main() {
  vec4 mv = modelViewMatrix * vec4(position + 0.5, 1.0);
  gl_Position = projectionMatrix * mv;
  gl_PointSize = clamp(uSize * uSpacing * uScreenScale / max(-mv.z, 0.01), 1.5, 10.0);
  vec4 world = modelMatrix * vec4(position + 0.5, 1.0);
  if (uMode == 0) vColor = turbo((world.z + uCentreZ - uZRange.x) / max(uZRange.y - uZRange.x, 1e-6));
  else if (uMode == 1) vColor = mix(vec3(0.08), vec3(1.0), clamp((intensity - uIRange.x) / max(uIRange.y - uIRange.x, 1e-6), 0.0, 1.0));
  else if (uMode == 2) vColor = turbo((gpsTime - uTRange.x) / max(uTRange.y - uTRange.x, 1e-6));
  else vColor = lineColor(line);
}`;

const FRAGMENT = `
precision highp float;
in vec3 vColor;
out vec4 color;
void main() {
  vec2 c = gl_PointCoord - 0.5;
  if (dot(c, c) > 0.25) discard;  // round points
  color = vec4(vColor, 1.0);
}`;

export class CloudView {
  constructor(container, { flight, cloud, meta, budget = 1_500_000, background = 0x0b1117 }) {
    this.container = container;
    this.flight = flight; this.cloud = cloud; this.meta = meta;
    this.budget = budget;
    this.renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: false });
    this.pixelRatio = Math.min(window.devicePixelRatio || 1, 2);
    this.resolution = 1;
    this.renderer.setPixelRatio(this.pixelRatio);
    this.renderer.setClearColor(background, 1);
    this.background = background;
    container.append(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(55, 1, 0.1, meta.side * 20);
    this.camera.up.set(0, 0, 1);
    const r = meta.ranges;
    this.uniforms = {
      uMode: { value: 0 }, uZRange: { value: new THREE.Vector2(r.z[0], r.z[1]) },
      uIRange: { value: new THREE.Vector2(r.intensity[0], Math.max(r.intensity[1], r.intensity[0] + 1)) },
      uTRange: { value: new THREE.Vector2(r.gps_time[0], r.gps_time[1]) }, uCentreZ: { value: meta.centre[2] },
      uSize: { value: 1.6 }, uScreenScale: { value: 500 },
    };
    this.material = new THREE.RawShaderMaterial({ vertexShader: VERTEX, fragmentShader: FRAGMENT, glslVersion: THREE.GLSL3, uniforms: { ...this.uniforms, uSpacing: { value: 1 } } });
    this.nodes = meta.nodes.map((n, i) => this._node(n, i));
    for (const n of this.nodes) if (n.parent >= 0) this.nodes[n.parent].children.push(n);
    this.root = this.nodes[0];
    this.loading = 0; this.loadedPoints = 0; this.visiblePoints = 0; this.frame = 0; this.needsUpdate = true;
    this.frustum = new THREE.Frustum(); this.projScreen = new THREE.Matrix4();
    this.onFrame = null;
    this._resize();
    this.resizeObserver = new ResizeObserver(() => { this._resize(); this.needsUpdate = true; });
    this.resizeObserver.observe(container);
  }

  _node([level, x, y, z, count, offset, parent], index) {
    const m = this.meta, size = m.side / 2 ** level;
    const min = new THREE.Vector3(m.origin[0] + x * size - m.centre[0], m.origin[1] + y * size - m.centre[1], m.origin[2] + z * size - m.centre[2]);
    const box = new THREE.Box3(min, min.clone().addScalar(size));
    return { index, level, count, offset, parent, size, min, box, centre: box.getCenter(new THREE.Vector3()), radius: size * 0.866,
      spacing: size / m.grid, children: [], state: 'idle', points: null, lastDrawn: 0 };
  }

  _resize() {
    const w = Math.max(1, this.container.clientWidth), h = Math.max(1, this.container.clientHeight);
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.uniforms.uScreenScale.value = (h * this.renderer.getPixelRatio()) / (2 * Math.tan((this.camera.fov * Math.PI) / 360));
  }

  // Fewer pixels while the camera moves on a slow renderer (1: full resolution).
  setResolution(scale) {
    if (scale === this.resolution) return;
    this.resolution = scale;
    this.renderer.setPixelRatio(this.pixelRatio * scale);
    this._resize();
    this.needsUpdate = true;
  }

  setMode(mode) { this.uniforms.uMode.value = COLOR_MODES[mode] ?? 0; this.needsUpdate = true; }
  setPointSize(s) { this.uniforms.uSize.value = s; this.needsUpdate = true; }
  setBudget(b) { this.budget = b; this.needsUpdate = true; }

  // Look at the whole cloud from the south, above; returns the point looked at.
  home() {
    const m = this.meta, lo = new THREE.Vector3(...m.origin), hi = new THREE.Vector3(...(m.bounds_max || m.origin.map((v) => v + m.side)));
    const centre = lo.clone().add(hi).multiplyScalar(0.5).sub(new THREE.Vector3(...m.centre));
    const radius = Math.max(hi.clone().sub(lo).length() / 2, 1);
    const distance = radius / Math.sin((this.camera.fov * Math.PI) / 360) * 0.85;
    this.camera.position.copy(centre).add(new THREE.Vector3(0.25, -0.8, 0.55).normalize().multiplyScalar(distance));
    this.camera.lookAt(centre);
    this.needsUpdate = true;
    return centre;
  }

  _priority(node) {
    const d = Math.max(node.centre.distanceTo(this.camera.position) - node.radius, 0.01);
    return (node.radius / d) * this.uniforms.uScreenScale.value;
  }

  // Choose the nodes to draw this frame; start loading the missing ones.
  update() {
    this.camera.updateMatrixWorld();
    this.projScreen.multiplyMatrices(this.camera.projectionMatrix, this.camera.matrixWorldInverse);
    this.frustum.setFromProjectionMatrix(this.projScreen);
    this.frame++;
    const queue = [[Infinity, this.root]], wanted = [];
    let points = 0;
    while (queue.length) {
      let best = 0;
      for (let i = 1; i < queue.length; i++) if (queue[i][0] > queue[best][0]) best = i;
      const [prio, node] = queue.splice(best, 1)[0];
      if (!this.frustum.intersectsBox(node.box)) continue;
      const left = this.budget - points;
      if (left < Math.min(node.count, 1000)) continue;
      const shown = Math.min(node.count, left);  // nodes are shuffled: a prefix is an even sample
      points += shown;
      if (node.state === 'loaded') {
        node.lastDrawn = this.frame; node.shown = shown;
        node.points.geometry.setDrawRange(0, shown);
        node.points.material.uniforms.uSpacing.value = node.spacing * Math.sqrt(node.count / shown);  // a sparser sample: bigger points
      } else wanted.push([prio, node]);
      if (node.state !== 'loaded' || shown < node.count) continue;  // refine only below what is on screen
      for (const c of node.children) { const p = this._priority(c); if (p > MIN_NODE_PX) queue.push([p, c]); }
    }
    let visible = 0;
    for (const n of this.nodes) if (n.points) { n.points.visible = n.lastDrawn === this.frame; if (n.points.visible) visible += n.shown; }
    this.visiblePoints = visible;
    wanted.sort((a, b) => b[0] - a[0]);
    for (const [, node] of wanted) { if (this.loading >= MAX_LOADING) break; if (node.state === 'idle') this._load(node); }
    this._evict();
    this.pending = wanted.length;
  }

  async _load(node) {
    node.state = 'loading'; this.loading++;
    try {
      const buf = await getBinary(`/api/flight/tile?${q({ f: this.flight, cloud: this.cloud, node: node.index })}`);
      if (this.disposed) return;
      const n = node.count, pad = (b) => (b + 3) & ~3;
      const pos = new Uint16Array(buf, 0, 3 * n);
      const o1 = pad(6 * n), o2 = o1 + pad(2 * n), o3 = o2 + 4 * n;
      const g = new THREE.BufferGeometry();
      g.setAttribute('position', new THREE.BufferAttribute(pos, 3));
      g.setAttribute('intensity', new THREE.BufferAttribute(new Uint16Array(buf, o1, n), 1));
      g.setAttribute('gpsTime', new THREE.BufferAttribute(new Float32Array(buf, o2, n), 1));
      g.setAttribute('line', new THREE.BufferAttribute(new Uint16Array(buf, o3, n), 1));
      g.boundingSphere = new THREE.Sphere(new THREE.Vector3(32768, 32768, 32768), 56756);
      const mat = this.material.clone();
      mat.uniforms = { ...this.uniforms, uSpacing: { value: node.spacing } };
      const pts = new THREE.Points(g, mat);
      pts.position.copy(node.min);
      pts.scale.setScalar(node.size / 65536);
      pts.frustumCulled = false;
      pts.visible = false;
      pts.matrixAutoUpdate = false; pts.updateMatrix();
      this.scene.add(pts);
      node.points = pts; node.state = 'loaded'; this.loadedPoints += n;
    } catch (e) {
      node.state = 'failed'; console.error(e);
    } finally {
      this.loading--; this.needsUpdate = true;
    }
  }

  _evict() {
    const limit = 3 * this.budget;
    if (this.loadedPoints <= limit) return;
    const loaded = this.nodes.filter((n) => n.state === 'loaded' && n.lastDrawn !== this.frame && n.level > 0).sort((a, b) => a.lastDrawn - b.lastDrawn);
    for (const n of loaded) {
      if (this.loadedPoints <= limit) break;
      this.scene.remove(n.points); n.points.geometry.dispose(); n.points.material.dispose();
      n.points = null; n.state = 'idle'; this.loadedPoints -= n.count;
    }
  }

  render() {
    if (this.needsUpdate || this.loading || this.pending) { this.update(); this.needsUpdate = false; }
    this.renderer.render(this.scene, this.camera);
  }

  // How much of the canvas the points cover and how many colours they show (read back from WebGL;
  // the background is read from a frame drawn without points, as the renderer writes it).
  pixelStats() {
    const gl = this.renderer.getContext(), w = gl.drawingBufferWidth, h = gl.drawingBufferHeight;
    const shown = this.scene.children.filter((c) => c.visible);
    shown.forEach((c) => { c.visible = false; });
    this.renderer.render(this.scene, this.camera);
    const bg = new Uint8Array(4);
    gl.readPixels(w >> 1, h >> 1, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, bg);
    shown.forEach((c) => { c.visible = true; });
    this.renderer.render(this.scene, this.camera);
    const px = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
    let drawn = 0; const colours = new Set();
    for (let i = 0; i < px.length; i += 4) {
      if (Math.abs(px[i] - bg[0]) + Math.abs(px[i + 1] - bg[1]) + Math.abs(px[i + 2] - bg[2]) > 12) { drawn++; colours.add((px[i] >> 4) << 8 | (px[i + 1] >> 4) << 4 | (px[i + 2] >> 4)); }
    }
    return { width: w, height: h, drawn_fraction: drawn / (w * h), colours: colours.size, background: [bg[0], bg[1], bg[2]] };
  }

  dispose() {
    this.disposed = true;
    this.resizeObserver.disconnect();
    for (const n of this.nodes) if (n.points) { n.points.geometry.dispose(); n.points.material.dispose(); }
    this.renderer.dispose();
    this.renderer.domElement.remove();
  }
}

export { THREE };
