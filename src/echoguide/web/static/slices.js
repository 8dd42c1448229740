// Three orthogonal slices through the instrument tip (or the volume centre when no tip is known):
// lateral-depth (x-z, at the tip's j), elevation-depth (y-z, at the tip's i), lateral-elevation (x-y, at
// the tip's k: a C-scan). Grey = raw echo (v / 255), depth downwards; crosshair at the tip (green), the
// instrument axis projected orthogonally onto each slice and the tip (yellow), the target as a magenta ring;
// depths outside the depth range are dimmed. Own WebGL2 context, or Canvas 2D where WebGL2 is unavailable
// (slices2d.js, the same picture).
//
// Layout (sliceLayout): one scale (px per mm) for all three so sizes compare, each panel whole inside the
// canvas, below a row for its label.

import { program } from "./renderer.js";

/** Overlay colours of the slices (0..255), shown by the legend. */
export const SLICE_COLORS = {
  crosshair: [51, 255, 102], axis: [255, 230, 41], target: [255, 69, 255],
};
export const DIM_OUTSIDE_DEPTH = 0.35; // grey factor of depths outside the depth range
export const LABEL_PX = 18;             // the label row above the panels (CSS px)
const GAP_PX = 10, PAD_PX = 6;

const glsl = (c) => `vec3(${c.map((x) => (x / 255).toFixed(4)).join(", ")})`;

const VS = `#version 300 es
void main() {
  vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
  gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}`;

const FS = `#version 300 es
precision highp float;
uniform highp sampler3D uVol;
uniform vec3 uDims;          // nx, ny, nz
uniform vec2 uOrigin, uSize; // viewport, GL pixels
uniform int uAxisU, uAxisV;  // index axes along the slice's horizontal and vertical (downwards)
uniform vec3 uFixed;         // ijk of the slice point (the tip)
uniform vec3 uTipIjk, uDirIjk, uTargetIjk; // ijk of the tip, the axis direction per mm (ijk / mm), target
uniform vec3 uSpacing;       // mm per index step
uniform float uAxisLen;      // mm
uniform bool uHasTip, uHasDir, uHasTarget;
uniform vec4 uZRow;          // us-frame depth z of an ijk: dot(uZRow, vec4(ijk, 1))
uniform vec2 uDepthRange;    // near, far (mm)
out vec4 outColor;
void main() {
  vec2 f = (gl_FragCoord.xy - uOrigin) / uSize;   // 0..1, y up
  vec3 ijk = uFixed;
  ijk[uAxisU] = f.x * (uDims[uAxisU] - 1.0);
  ijk[uAxisV] = (1.0 - f.y) * (uDims[uAxisV] - 1.0);
  float g = texture(uVol, (ijk + 0.5) / uDims).r;
  float z = dot(uZRow, vec4(ijk, 1.0));
  if (z < uDepthRange.x || z > uDepthRange.y) g *= ${DIM_OUTSIDE_DEPTH.toFixed(2)};
  vec3 c = vec3(g);
  // mm per screen pixel along this slice
  float mmPerPx = max(uSpacing[uAxisU] * (uDims[uAxisU] - 1.0) / uSize.x, uSpacing[uAxisV] * (uDims[uAxisV] - 1.0) / uSize.y);
  vec2 here = vec2(ijk[uAxisU] * uSpacing[uAxisU], ijk[uAxisV] * uSpacing[uAxisV]);
  if (uHasTip) {
    vec2 tip = vec2(uTipIjk[uAxisU] * uSpacing[uAxisU], uTipIjk[uAxisV] * uSpacing[uAxisV]);
    vec2 dd = abs(here - tip);
    bool cross = (dd.x < 0.6 * mmPerPx && dd.y > 2.5 && dd.y < 7.0) || (dd.y < 0.6 * mmPerPx && dd.x > 2.5 && dd.x < 7.0);
    if (cross) c = ${glsl(SLICE_COLORS.crosshair)};
    if (uHasDir) {
      vec2 d = vec2(uDirIjk[uAxisU] * uSpacing[uAxisU], uDirIjk[uAxisV] * uSpacing[uAxisV]); // mm per mm, in-plane part
      float L = dot(d, d);
      if (L > 1e-6) {
        float t = clamp(dot(here - tip, d) / L, 0.0, uAxisLen);
        if (length(here - (tip + t * d)) < 0.8 * mmPerPx) c = mix(c, ${glsl(SLICE_COLORS.axis)}, 0.85);
      }
    }
    if (length(here - tip) < 1.6 * mmPerPx) c = ${glsl(SLICE_COLORS.axis)};
  }
  if (uHasTarget) {
    vec2 tg = vec2(uTargetIjk[uAxisU] * uSpacing[uAxisU], uTargetIjk[uAxisV] * uSpacing[uAxisV]);
    float r = length(here - tg);
    if (abs(r - 4.0 * mmPerPx) < 0.7 * mmPerPx) c = ${glsl(SLICE_COLORS.target)};
  }
  outColor = vec4(c, 1.0);
}`;

export const SLICES = [
  { name: "lateral-depth (x-z)", u: 0, v: 2 },
  { name: "elevation-depth (y-z)", u: 1, v: 2 },
  { name: "lateral-elevation (x-y)", u: 0, v: 1 },
];

/**
 * The three panels side by side in a W x H canvas, each with the aspect of its physical extent, at one scale,
 * whole inside the canvas below the label row: [{x, top, w, h}] (canvas px from the top-left).
 */
export function sliceLayout(W, H, g) {
  const ext = SLICES.map((s) => [g.spacingMm[s.u] * (g.dims[s.u] - 1), g.spacingMm[s.v] * (g.dims[s.v] - 1)]);
  const total = ext.reduce((a, e) => a + e[0], 0);
  const availW = W - 2 * PAD_PX - 2 * GAP_PX, availH = H - LABEL_PX - PAD_PX;
  const s = Math.max(0, Math.min(availW / total, availH / Math.max(...ext.map((e) => e[1]))));
  let x = PAD_PX;
  return ext.map((e) => {
    const w = Math.max(1, Math.floor(e[0] * s)), h = Math.max(1, Math.floor(e[1] * s));
    const panel = { x, top: LABEL_PX, w, h };
    x += w + GAP_PX;
    return panel;
  });
}

/** What the slices show of a state: the slice point, tip, axis direction (ijk per mm) and target, in ijk. */
export function sliceMarks(g, state) {
  const ok = (v) => Array.isArray(v) && v.length === 3 && v.every(Number.isFinite);
  const ins = (state && state.instrument) || {};
  const tg = (state && state.target) || {};
  const hasTip = ok(ins.tip_mm);
  const center = g.dims.map((n) => (n - 1) / 2);
  const tipIjk = hasTip ? g.toIjk(ins.tip_mm) : center;
  const fixed = tipIjk.map((x, a) => Math.min(Math.max(x, 0), g.dims[a] - 1));
  const hasDir = hasTip && ok(ins.direction) && Math.hypot(...ins.direction) > 0;
  let dirIjk = [0, 0, 0];
  if (hasDir) {
    const d = ins.direction, M = g.ijkFromUs, n = Math.hypot(...d);
    dirIjk = [0, 1, 2].map((r) => (M[r][0] * d[0] + M[r][1] * d[1] + M[r][2] * d[2]) / n);
  }
  const hasTarget = ok(tg.position_mm);
  return { hasTip, hasDir, hasTarget, tipIjk, fixed, dirIjk, targetIjk: hasTarget ? g.toIjk(tg.position_mm) : [0, 0, 0],
           zRow: g.usFromIjk[2] };
}

export class SliceViews {
  constructor(canvas) {
    this.canvas = canvas;
    const gl = canvas.getContext("webgl2", { antialias: false, preserveDrawingBuffer: true });
    if (!gl) throw new Error("WebGL2 unavailable for the slice views");
    this.kind = "webgl2";
    this.gl = gl;
    this.prog = program(gl, VS, FS);
    this.vao = gl.createVertexArray();
    this.texture = null;
    this.geom = null;
    this.layout = [];
    this.renders = 0;
  }

  setVolume(geom, voxels) {
    const gl = this.gl;
    const [nx, ny, nz] = geom.dims;
    if (!this.texture || this.key !== geom.key) {
      if (this.texture) gl.deleteTexture(this.texture);
      this.texture = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_3D, this.texture);
      gl.texStorage3D(gl.TEXTURE_3D, 1, gl.R8, nx, ny, nz);
      gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
      gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
      for (const w of [gl.TEXTURE_WRAP_S, gl.TEXTURE_WRAP_T, gl.TEXTURE_WRAP_R]) gl.texParameteri(gl.TEXTURE_3D, w, gl.CLAMP_TO_EDGE);
      this.key = geom.key;
    }
    gl.bindTexture(gl.TEXTURE_3D, this.texture);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texSubImage3D(gl.TEXTURE_3D, 0, 0, 0, 0, nx, ny, nz, gl.RED, gl.UNSIGNED_BYTE, voxels);
    this.geom = geom;
  }

  /** Draw the three slices of the newest volume through the state's tip; depthRange: [near, far] mm. */
  render(state, depthRange = [0, 1e30]) {
    if (!this.geom) return;
    const gl = this.gl, g = this.geom, { p, u } = this.prog, H = this.canvas.height;
    this.layout = sliceLayout(this.canvas.width, H, g);
    const m = sliceMarks(g, state);
    gl.viewport(0, 0, this.canvas.width, H);
    gl.clearColor(0.07, 0.08, 0.1, 1);
    gl.clear(gl.COLOR_BUFFER_BIT);
    gl.useProgram(p);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_3D, this.texture);
    gl.uniform1i(u.uVol, 0);
    gl.uniform3fv(u.uDims, g.dims);
    gl.uniform3fv(u.uSpacing, g.spacingMm);
    gl.uniform3fv(u.uFixed, m.fixed);
    gl.uniform3fv(u.uTipIjk, m.tipIjk);
    gl.uniform3fv(u.uDirIjk, m.dirIjk);
    gl.uniform3fv(u.uTargetIjk, m.targetIjk);
    gl.uniform1f(u.uAxisLen, 40);
    gl.uniform1i(u.uHasTip, m.hasTip ? 1 : 0);
    gl.uniform1i(u.uHasDir, m.hasDir ? 1 : 0);
    gl.uniform1i(u.uHasTarget, m.hasTarget ? 1 : 0);
    gl.uniform4fv(u.uZRow, m.zRow);
    gl.uniform2f(u.uDepthRange, depthRange[0], depthRange[1]);
    gl.bindVertexArray(this.vao);
    SLICES.forEach((s, n) => {
      const b = this.layout[n];
      const vp = [b.x, H - b.top - b.h, b.w, b.h]; // GL: y from the bottom
      gl.viewport(...vp);
      gl.uniform2f(u.uOrigin, vp[0], vp[1]);
      gl.uniform2f(u.uSize, vp[2], vp[3]);
      gl.uniform1i(u.uAxisU, s.u);
      gl.uniform1i(u.uAxisV, s.v);
      gl.drawArrays(gl.TRIANGLES, 0, 3);
    });
    this.through = m.fixed;
    this.renders += 1;
  }
}
