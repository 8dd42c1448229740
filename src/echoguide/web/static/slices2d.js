// The three slices through the tip drawn with Canvas 2D, for browsers without WebGL2: the same layout, sampling
// (trilinear, clamped to the volume) and marks as the WebGL2 slice shader in slices.js, pixel by pixel on the CPU.

import { DIM_OUTSIDE_DEPTH, SLICES, SLICE_COLORS, sliceLayout, sliceMarks } from "./slices.js";

export class SliceViews2D {
  constructor(canvas) {
    this.canvas = canvas;
    const ctx = canvas.getContext("2d");
    if (!ctx) throw new Error("no Canvas 2D context for the slice views");
    this.kind = "canvas2d";
    this.ctx = ctx;
    this.geom = null;
    this.voxels = null;
    this.layout = [];
    this.renders = 0;
  }

  setVolume(geom, voxels) {
    this.geom = geom;
    this.voxels = voxels;
  }

  _sample(ijk) {
    const [nx, ny, nz] = this.geom.dims, v = this.voxels;
    const c = [0, 1, 2].map((a) => Math.min(Math.max(ijk[a], 0), this.geom.dims[a] - 1));
    const i0 = Math.min(Math.floor(c[0]), nx - 2), j0 = Math.min(Math.floor(c[1]), ny - 2), k0 = Math.min(Math.floor(c[2]), nz - 2);
    const fx = c[0] - i0, fy = c[1] - j0, fz = c[2] - k0;
    const at = (di, dj, dk) => v[((k0 + dk) * ny + (j0 + dj)) * nx + (i0 + di)];
    const c00 = at(0, 0, 0) + fx * (at(1, 0, 0) - at(0, 0, 0));
    const c01 = at(0, 1, 0) + fx * (at(1, 1, 0) - at(0, 1, 0));
    const c10 = at(0, 0, 1) + fx * (at(1, 0, 1) - at(0, 0, 1));
    const c11 = at(0, 1, 1) + fx * (at(1, 1, 1) - at(0, 1, 1));
    const c0 = c00 + fy * (c01 - c00), c1 = c10 + fy * (c11 - c10);
    return (c0 + fz * (c1 - c0)) / 255;
  }

  render(state, depthRange = [0, 1e30]) {
    if (!this.geom) return;
    const g = this.geom, ctx = this.ctx, W = this.canvas.width, H = this.canvas.height;
    this.layout = sliceLayout(W, H, g);
    const m = sliceMarks(g, state), sp = g.spacingMm, dims = g.dims;
    const col = (c) => c.map((x) => x / 255);
    const cross = col(SLICE_COLORS.crosshair), axis = col(SLICE_COLORS.axis), target = col(SLICE_COLORS.target);
    ctx.fillStyle = "rgb(18, 20, 26)";
    ctx.fillRect(0, 0, W, H);
    SLICES.forEach((s, n) => {
      const b = this.layout[n];
      const img = ctx.createImageData(b.w, b.h);
      const mmPerPx = Math.max(sp[s.u] * (dims[s.u] - 1) / b.w, sp[s.v] * (dims[s.v] - 1) / b.h);
      const tip = [m.tipIjk[s.u] * sp[s.u], m.tipIjk[s.v] * sp[s.v]];
      const d = [m.dirIjk[s.u] * sp[s.u], m.dirIjk[s.v] * sp[s.v]], L = d[0] * d[0] + d[1] * d[1];
      const tg = [m.targetIjk[s.u] * sp[s.u], m.targetIjk[s.v] * sp[s.v]];
      const ijk = m.fixed.slice();
      for (let row = 0; row < b.h; row++) {
        ijk[s.v] = ((row + 0.5) / b.h) * (dims[s.v] - 1);
        for (let cx = 0; cx < b.w; cx++) {
          ijk[s.u] = ((cx + 0.5) / b.w) * (dims[s.u] - 1);
          let gv = this._sample(ijk);
          const z = m.zRow[0] * ijk[0] + m.zRow[1] * ijk[1] + m.zRow[2] * ijk[2] + m.zRow[3];
          if (z < depthRange[0] || z > depthRange[1]) gv *= DIM_OUTSIDE_DEPTH;
          let c = [gv, gv, gv];
          const here = [ijk[s.u] * sp[s.u], ijk[s.v] * sp[s.v]];
          if (m.hasTip) {
            const dx = Math.abs(here[0] - tip[0]), dy = Math.abs(here[1] - tip[1]);
            if ((dx < 0.6 * mmPerPx && dy > 2.5 && dy < 7) || (dy < 0.6 * mmPerPx && dx > 2.5 && dx < 7)) c = cross;
            if (m.hasDir && L > 1e-6) {
              const t = Math.min(Math.max(((here[0] - tip[0]) * d[0] + (here[1] - tip[1]) * d[1]) / L, 0), 40);
              if (Math.hypot(here[0] - (tip[0] + t * d[0]), here[1] - (tip[1] + t * d[1])) < 0.8 * mmPerPx) {
                c = c.map((x, a) => x * 0.15 + axis[a] * 0.85);
              }
            }
            if (Math.hypot(dx, dy) < 1.6 * mmPerPx) c = axis;
          }
          if (m.hasTarget && Math.abs(Math.hypot(here[0] - tg[0], here[1] - tg[1]) - 4 * mmPerPx) < 0.7 * mmPerPx) c = target;
          const o = (row * b.w + cx) * 4;
          img.data[o] = Math.round(255 * c[0]); img.data[o + 1] = Math.round(255 * c[1]);
          img.data[o + 2] = Math.round(255 * c[2]); img.data[o + 3] = 255;
        }
      }
      ctx.putImageData(img, b.x, b.top);
    });
    this.through = m.fixed;
    this.renders += 1;
  }
}
