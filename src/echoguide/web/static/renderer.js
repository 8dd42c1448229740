// WebGL2 ray caster: the same sampling and front-to-back compositing as echoguide.render.raycast
// (thesis Eqs. 2.1-2.2), from a 3D texture of the *classified* volume (pre-classification, as the CPU
// reference: each voxel mapped by the 256-entry transfer LUT, then trilinear interpolation), plus
// overlays drawn per eye with the same camera, dimmed where the volume occludes them.
//
// Per pixel: the ray through the pixel centre (Camera convention of camera.js), intersected with the box
// [0, n-1]^3 in voxel-index space; samples at t_k = t_in + k step_mm, K = floor((t_out - t_in)/step + 1e-6) + 1;
// i_{k+1} = i_k + (1 - o_k) I_k, o_{k+1} = o_k + (1 - o_k) I_k; stop once 1 - o <= term.
// The depth range (near, far) limits [t_in, t_out] further to the beam depths near <= z <= far (us-frame z, mm
// from the transducer face) before the samples are placed: render(..., depth_range_mm=(near, far)) on the CPU.

import { sub, norm, normalize } from "./camera.js";

const MAX_SAMPLES = 4096;
export const EARLY_TERMINATION = 0.5 / 255; // echoguide.render.DEFAULT_EARLY_TERMINATION
export const STYLE = { // echoguide.render.OverlayStyle defaults
  instrumentLengthMm: 40, crossHalfLengthMm: 7, normalLengthMm: 10, lineWidthPx: 2, pointRadiusPx: 4,
  arrowHeadPx: 8, occludedAlpha: 0.35, depthToleranceMm: 3, hitOpacity: 0.5,
  instrumentColor: [255, 230, 40], targetColor: [255, 70, 255], normalColor: [255, 150, 60], portColor: [240, 240, 240],
};

const MARCH_GLSL = `
uniform highp sampler3D uVol;
uniform mat4 uIjkFromUs;
uniform vec3 uDims;
uniform float uStepMm;
// Ray parameter interval [tn, tf] inside the index box [0, n-1]^3, clipped to t >= 0 (CPU _slab).
bool slab(vec3 o, vec3 d, out float tn, out float tf) {
  tn = 0.0; tf = 1e30;
  for (int a = 0; a < 3; a++) {
    float hi = uDims[a] - 1.0;
    if (abs(d[a]) < 1e-15) {
      if (o[a] < 0.0 || o[a] > hi) return false;
    } else {
      float ta = (0.0 - o[a]) / d[a];
      float tb = (hi - o[a]) / d[a];
      tn = max(tn, min(ta, tb));
      tf = min(tf, max(ta, tb));
    }
  }
  return tn <= tf;
}
// [tn, tf] limited to where the us-frame depth ez + t dz lies in uDepthRange (CPU _depth_clip).
uniform vec2 uDepthRange;
bool depthClip(float ez, float dz, inout float tn, inout float tf) {
  if (abs(dz) < 1e-15) return ez >= uDepthRange.x && ez <= uDepthRange.y && tn <= tf;
  float ta = (uDepthRange.x - ez) / dz;
  float tb = (uDepthRange.y - ez) / dz;
  tn = max(tn, min(ta, tb));
  tf = min(tf, max(ta, tb));
  return tn <= tf;
}
float sampleAt(vec3 p) { return texture(uVol, (p + 0.5) / uDims).r; }
`;

const VS_FULLSCREEN = `#version 300 es
void main() {
  vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
  gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}`;

const FS_RAYCAST = `#version 300 es
precision highp float;
${MARCH_GLSL}
uniform vec3 uEye, uFwd, uRight, uUp;
uniform float uTanHalf, uTerm;
uniform vec2 uSize, uOrigin;
out vec4 outColor;
void main() {
  vec2 pix = gl_FragCoord.xy - uOrigin;          // (col + 0.5, height - row - 0.5)
  float halfH = uSize.y * 0.5;
  float xn = (pix.x - uSize.x * 0.5) / halfH * uTanHalf;
  float yn = (halfH - (uSize.y - pix.y)) / halfH * uTanHalf;
  vec3 d = normalize(uFwd + xn * uRight + yn * uUp);
  vec3 o = (uIjkFromUs * vec4(uEye, 1.0)).xyz;
  vec3 dd = mat3(uIjkFromUs) * d;
  float tn, tf;
  float inten = 0.0, opac = 0.0;
  if (slab(o, dd, tn, tf) && depthClip(uEye.z, d.z, tn, tf)) {
    int n = int(floor((tf - tn) / uStepMm + 1e-6)) + 1;
    vec3 p0 = o + dd * tn;
    vec3 s = dd * uStepMm;
    for (int k = 0; k < ${MAX_SAMPLES}; k++) {
      if (k >= n) break;
      float v = sampleAt(p0 + float(k) * s);
      if (v != 0.0) {
        float rem = 1.0 - opac;
        inten += rem * v;
        opac += rem * v;
        if (1.0 - opac <= uTerm) break;
      }
    }
  }
  inten = clamp(inten, 0.0, 1.0);
  outColor = vec4(inten, inten, inten, 1.0);
}`;

const VS_OVERLAY = `#version 300 es
layout(location = 0) in vec2 aPix;    // continuous [col, row] of the eye image (pixel centres at integers)
layout(location = 1) in vec4 aColor;
layout(location = 2) in vec3 aPos;    // the 3D point (mm, us frame) this vertex belongs to, for occlusion
uniform vec2 uSize;
out vec4 vColor;
out vec3 vPos;
void main() {
  vec2 ndc = vec2((aPix.x + 0.5) / uSize.x * 2.0 - 1.0, 1.0 - (aPix.y + 0.5) / uSize.y * 2.0);
  gl_Position = vec4(ndc, 0.0, 1.0);
  vColor = aColor;
  vPos = aPos;
}`;

// Occlusion as in echoguide.render.overlay: a sample is occluded when the first depth at which the ray's
// opacity exceeds hitOpacity lies more than depthToleranceMm in front of it; occluded: alpha x occludedAlpha.
const FS_OVERLAY = `#version 300 es
precision highp float;
${MARCH_GLSL}
uniform vec3 uEye;
uniform float uTol, uHit, uOccludedAlpha;
uniform bool uOcclusion;
in vec4 vColor;
in vec3 vPos;
out vec4 outColor;
void main() {
  float alpha = vColor.a;
  if (uOcclusion) {
    vec3 rel = vPos - uEye;
    float target = length(rel);
    vec3 d = rel / target;
    vec3 o = (uIjkFromUs * vec4(uEye, 1.0)).xyz;
    vec3 dd = mat3(uIjkFromUs) * d;
    float tn, tf;
    if (slab(o, dd, tn, tf) && depthClip(uEye.z, d.z, tn, tf)) {
      int n = int(floor((tf - tn) / uStepMm + 1e-6)) + 1;
      float opac = 0.0;
      for (int k = 0; k < ${MAX_SAMPLES}; k++) {
        float t = tn + float(k) * uStepMm;
        if (k >= n || t >= target - uTol) break;
        float v = sampleAt(o + dd * t);
        opac += (1.0 - opac) * v;
        if (opac > uHit) { alpha *= uOccludedAlpha; break; }
      }
    }
  }
  outColor = vec4(vColor.rgb * alpha, alpha);   // premultiplied
}`;

function compile(gl, type, src) {
  const sh = gl.createShader(type);
  gl.shaderSource(sh, src);
  gl.compileShader(sh);
  if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) {
    throw new Error(`shader compile failed: ${gl.getShaderInfoLog(sh)}`);
  }
  return sh;
}

export function program(gl, vs, fs) {
  const p = gl.createProgram();
  gl.attachShader(p, compile(gl, gl.VERTEX_SHADER, vs));
  gl.attachShader(p, compile(gl, gl.FRAGMENT_SHADER, fs));
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(`program link failed: ${gl.getProgramInfoLog(p)}`);
  const uniforms = {};
  const n = gl.getProgramParameter(p, gl.ACTIVE_UNIFORMS);
  for (let i = 0; i < n; i++) {
    const info = gl.getActiveUniform(p, i);
    uniforms[info.name.replace(/\[0\]$/, "")] = gl.getUniformLocation(p, info.name);
  }
  return { p, u: uniforms };
}

/** Column-major Float32Array of a row-major 4x4. */
export function mat4ColumnMajor(M) {
  const out = new Float32Array(16);
  for (let r = 0; r < 4; r++) for (let c = 0; c < 4; c++) out[c * 4 + r] = M[r][c];
  return out;
}

// float32 -> IEEE half bits (round to nearest even), for the R16F classified texture
const f32 = new Float32Array(1);
const u32 = new Uint32Array(f32.buffer);
export function toHalf(x) {
  f32[0] = x;
  const b = u32[0];
  const sign = (b >>> 16) & 0x8000;
  const exp = (b >>> 23) & 0xff;
  let mant = b & 0x7fffff;
  if (exp === 0xff) return sign | 0x7c00 | (mant ? 0x200 : 0);
  let e = exp - 127 + 15;
  if (e >= 0x1f) return sign | 0x7c00;
  if (e <= 0) {
    if (e < -10) return sign;
    mant |= 0x800000;
    const shift = 14 - e;
    let h = mant >>> shift;
    const rem = mant & ((1 << shift) - 1);
    const halfway = 1 << (shift - 1);
    if (rem > halfway || (rem === halfway && (h & 1))) h += 1;
    return sign | h;
  }
  let h = sign | (e << 10) | (mant >>> 13);
  const rem = mant & 0x1fff;
  if (rem > 0x1000 || (rem === 0x1000 && (h & 1))) h += 1;
  return h;
}

export class VolumeRenderer {
  /** @param {WebGL2RenderingContext} gl */
  constructor(gl) {
    this.gl = gl;
    this.raycast = program(gl, VS_FULLSCREEN, FS_RAYCAST);
    this.overlay = program(gl, VS_OVERLAY, FS_OVERLAY);
    this.vao = gl.createVertexArray();
    this.overlayVao = gl.createVertexArray();
    this.overlayBuf = gl.createBuffer();
    gl.bindVertexArray(this.overlayVao);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.overlayBuf);
    const stride = 9 * 4;
    gl.enableVertexAttribArray(0);
    gl.vertexAttribPointer(0, 2, gl.FLOAT, false, stride, 0);
    gl.enableVertexAttribArray(1);
    gl.vertexAttribPointer(1, 4, gl.FLOAT, false, stride, 8);
    gl.enableVertexAttribArray(2);
    gl.vertexAttribPointer(2, 3, gl.FLOAT, false, stride, 24);
    gl.bindVertexArray(null);
    this.texture = null;
    this.geom = null;
    this.raw = null;          // the newest raw voxels (Uint8Array), kept to reclassify on a transfer change
    this.lutKey = null;
    this.halfLut = new Uint16Array(256);
    this.classified = null;
    this.depthRange = [0, 1e30];
  }

  /** The beam depths (us-frame z, mm) [near, far] the rays are limited to (the settings' depth_range_mm). */
  setDepthRange(range) { this.depthRange = [range[0], range[1]]; }

  /** Set the transfer LUT (256 floats in [0, 1], exactly the server's ultrasound_transfer). */
  setTransfer(lut) {
    const key = lut.join(",");
    if (key === this.lutKey) return false;
    this.lutKey = key;
    for (let n = 0; n < 256; n++) this.halfLut[n] = toHalf(lut[n]);
    if (this.raw) this._upload();
    return true;
  }

  /** Upload a volume: geometry from volumeGeometry(), voxels Uint8Array (nz*ny*nx, i fastest). */
  setVolume(geom, voxels) {
    this.geom = geom;
    this.raw = voxels;
    if (this.lutKey !== null) this._upload();
  }

  _upload() {
    const gl = this.gl;
    const [nx, ny, nz] = this.geom.dims;
    const n = nx * ny * nz;
    if (!this.classified || this.classified.length !== n) this.classified = new Uint16Array(n);
    const lut = this.halfLut, src = this.raw, dst = this.classified;
    for (let i = 0; i < n; i++) dst[i] = lut[src[i]];
    if (!this.texture || this.texDims !== this.geom.key) {
      if (this.texture) gl.deleteTexture(this.texture);
      this.texture = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_3D, this.texture);
      gl.texStorage3D(gl.TEXTURE_3D, 1, gl.R16F, nx, ny, nz);
      gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
      gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
      for (const w of [gl.TEXTURE_WRAP_S, gl.TEXTURE_WRAP_T, gl.TEXTURE_WRAP_R]) gl.texParameteri(gl.TEXTURE_3D, w, gl.CLAMP_TO_EDGE);
      this.texDims = this.geom.key;
    }
    gl.bindTexture(gl.TEXTURE_3D, this.texture);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texSubImage3D(gl.TEXTURE_3D, 0, 0, 0, 0, nx, ny, nz, gl.RED, gl.HALF_FLOAT, dst);
    this.uploaded = true;
  }

  get ready() { return !!this.uploaded; }

  _volumeUniforms(u) {
    const gl = this.gl;
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_3D, this.texture);
    gl.uniform1i(u.uVol, 0);
    gl.uniformMatrix4fv(u.uIjkFromUs, false, mat4ColumnMajor(this.geom.ijkFromUs));
    gl.uniform3fv(u.uDims, this.geom.dims);
    gl.uniform1f(u.uStepMm, Math.min(...this.geom.spacingMm)); // step_voxels = 1
    gl.uniform2f(u.uDepthRange, this.depthRange[0], this.depthRange[1]);
  }

  /**
   * Render one eye into the viewport (x, y, w, h) (GL pixel coordinates, y from the bottom).
   * colorMask: [r, g, b] for anaglyph channels. overlays: list of primitives from buildOverlays().
   */
  renderEye(cam, viewport, { colorMask = [true, true, true], overlays = null, occlusion = true } = {}) {
    const gl = this.gl;
    const [x, y, w, h] = viewport;
    gl.viewport(x, y, w, h);
    gl.colorMask(colorMask[0], colorMask[1], colorMask[2], true);
    if (this.ready) {
      const { p, u } = this.raycast;
      gl.useProgram(p);
      this._volumeUniforms(u);
      gl.uniform3fv(u.uEye, cam.eye);
      gl.uniform3fv(u.uFwd, cam.forward);
      gl.uniform3fv(u.uRight, cam.right);
      gl.uniform3fv(u.uUp, cam.trueUp);
      gl.uniform1f(u.uTanHalf, cam.tanHalfFov);
      gl.uniform1f(u.uTerm, EARLY_TERMINATION);
      gl.uniform2f(u.uSize, w, h);
      gl.uniform2f(u.uOrigin, x, y);
      gl.bindVertexArray(this.vao);
      gl.drawArrays(gl.TRIANGLES, 0, 3);
    }
    if (overlays && overlays.length) this._drawOverlays(cam, [w, h], overlays, occlusion && this.ready);
    gl.colorMask(true, true, true, true);
  }

  _drawOverlays(cam, size, prims, occlusion) {
    const gl = this.gl;
    const verts = triangulate(cam, prims);
    if (!verts.length) return;
    const { p, u } = this.overlay;
    gl.useProgram(p);
    if (this.ready) this._volumeUniforms(u);
    gl.uniform2f(u.uSize, size[0], size[1]);
    gl.uniform3fv(u.uEye, cam.eye);
    gl.uniform1f(u.uTol, STYLE.depthToleranceMm);
    gl.uniform1f(u.uHit, STYLE.hitOpacity);
    gl.uniform1f(u.uOccludedAlpha, STYLE.occludedAlpha);
    gl.uniform1i(u.uOcclusion, occlusion ? 1 : 0);
    gl.bindVertexArray(this.overlayVao);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.overlayBuf);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(verts), gl.STREAM_DRAW);
    gl.enable(gl.BLEND);
    gl.blendFunc(gl.ONE, gl.ONE_MINUS_SRC_ALPHA);
    gl.drawArrays(gl.TRIANGLES, 0, verts.length / 9);
    gl.disable(gl.BLEND);
    gl.bindVertexArray(null);
  }
}

// ---------------------------------------------------------------- overlays

/**
 * Overlay primitives from a hub state (schema in echoguide/web/hub.py), honouring the overlay switches.
 * Each primitive: {kind: "segment", a, b, color} | {kind: "point", p, color, radius} | {kind: "ring", p, color, radius}
 * | {kind: "arrow", a, b, color}; positions mm in the us frame.
 */
export function buildOverlays(state, switches = {}) {
  const out = [];
  if (!state) return out;
  const ok = (v) => Array.isArray(v) && v.length === 3 && v.every(Number.isFinite);
  const col = (c) => [c[0] / 255, c[1] / 255, c[2] / 255];
  const ins = state.instrument || {};
  if (switches.instrument !== false && ok(ins.tip_mm)) {
    if (ok(ins.direction) && norm(ins.direction) > 0) {
      const d = normalize(ins.direction);
      const b = ins.tip_mm.map((t, i) => t + d[i] * STYLE.instrumentLengthMm);
      out.push({ kind: "segment", a: ins.tip_mm, b, color: col(STYLE.instrumentColor) });
    }
    out.push({ kind: "point", p: ins.tip_mm, color: col(STYLE.instrumentColor), radius: STYLE.pointRadiusPx, tag: "tip" });
  }
  const tg = state.target || {};
  if (switches.target !== false && ok(tg.position_mm)) {
    const c = tg.position_mm, L = STYLE.crossHalfLengthMm;
    for (const dir of [tg.direction1, tg.direction2]) {
      if (ok(dir) && norm(dir) > 0) {
        const d = normalize(dir);
        out.push({ kind: "segment", a: c.map((x, i) => x - d[i] * L), b: c.map((x, i) => x + d[i] * L), color: col(STYLE.targetColor) });
      }
    }
    if (ok(tg.normal) && norm(tg.normal) > 0) {
      const d = normalize(tg.normal);
      out.push({ kind: "arrow", a: c, b: c.map((x, i) => x + d[i] * STYLE.normalLengthMm), color: col(STYLE.normalColor) });
    }
    out.push({ kind: "point", p: c, color: col(STYLE.targetColor), radius: STYLE.pointRadiusPx * 0.75, tag: "target" });
  }
  const rb = state.robot || {};
  if (switches.port !== false && ok(rb.port_mm)) {
    out.push({ kind: "ring", p: rb.port_mm, color: col(STYLE.portColor), radius: 7 });
    out.push({ kind: "point", p: rb.port_mm, color: col(STYLE.portColor), radius: 2, tag: "port" });
  }
  return out;
}

/** Triangles (x, y, r, g, b, a, px, py, pz per vertex) of the primitives projected with cam. */
export function triangulate(cam, prims, lineWidth = STYLE.lineWidthPx) {
  const v = [];
  const push = (pix, c, p3) => v.push(pix[0], pix[1], c[0], c[1], c[2], 1, p3[0], p3[1], p3[2]);
  const quad = (pa, pb, p3a, p3b, c, width) => {
    const dx = pb[0] - pa[0], dy = pb[1] - pa[1];
    const len = Math.hypot(dx, dy);
    if (!(len > 1e-6)) return;
    const nx = (-dy / len) * width / 2, ny = (dx / len) * width / 2;
    const a1 = [pa[0] + nx, pa[1] + ny], a2 = [pa[0] - nx, pa[1] - ny];
    const b1 = [pb[0] + nx, pb[1] + ny], b2 = [pb[0] - nx, pb[1] - ny];
    push(a1, c, p3a); push(a2, c, p3a); push(b1, c, p3b);
    push(b1, c, p3b); push(a2, c, p3a); push(b2, c, p3b);
  };
  const disc = (center, p3, c, r, inner = 0) => {
    const n = 24;
    for (let k = 0; k < n; k++) {
      const t0 = (2 * Math.PI * k) / n, t1 = (2 * Math.PI * (k + 1)) / n;
      const o0 = [center[0] + r * Math.cos(t0), center[1] + r * Math.sin(t0)];
      const o1 = [center[0] + r * Math.cos(t1), center[1] + r * Math.sin(t1)];
      if (inner > 0) {
        const i0 = [center[0] + inner * Math.cos(t0), center[1] + inner * Math.sin(t0)];
        const i1 = [center[0] + inner * Math.cos(t1), center[1] + inner * Math.sin(t1)];
        push(i0, c, p3); push(o0, c, p3); push(o1, c, p3);
        push(i0, c, p3); push(o1, c, p3); push(i1, c, p3);
      } else {
        push(center, c, p3); push(o0, c, p3); push(o1, c, p3);
      }
    }
  };
  for (const pr of prims) {
    if (pr.kind === "segment" || pr.kind === "arrow") {
      // subdivide in 3D so the per-fragment occlusion point follows the line (about 4 px per piece)
      const pa = cam.project(pr.a), pb = cam.project(pr.b);
      if (!pa || !pb) continue;
      const pieces = Math.min(Math.max(Math.ceil(Math.hypot(pb[0] - pa[0], pb[1] - pa[1]) / 4), 1), 400);
      let prev3 = pr.a, prev = pa;
      for (let k = 1; k <= pieces; k++) {
        const t = k / pieces;
        const p3 = [0, 1, 2].map((i) => pr.a[i] * (1 - t) + pr.b[i] * t);
        const pp = cam.project(p3);
        if (!pp) break;
        quad(prev, pp, prev3, p3, pr.color, lineWidth);
        prev = pp; prev3 = p3;
      }
      if (pr.kind === "arrow") {
        const dx = pb[0] - pa[0], dy = pb[1] - pa[1], len = Math.hypot(dx, dy);
        if (len > 1e-6) {
          const ux = dx / len, uy = dy / len, hl = STYLE.arrowHeadPx;
          for (const s of [1, -1]) {
            const tip = [pb[0], pb[1]];
            const back = [pb[0] - hl * (ux * Math.cos(0.45) - s * uy * Math.sin(0.45)),
                          pb[1] - hl * (uy * Math.cos(0.45) + s * ux * Math.sin(0.45))];
            quad(tip, back, pr.b, pr.b, pr.color, lineWidth);
          }
        }
      }
    } else if (pr.kind === "point") {
      const pp = cam.project(pr.p);
      if (pp) disc(pp, pr.p, pr.color, pr.radius);
    } else if (pr.kind === "ring") {
      const pp = cam.project(pr.p);
      if (pp) disc(pp, pr.p, pr.color, pr.radius, pr.radius - lineWidth);
    }
  }
  return v;
}

export { sub };
