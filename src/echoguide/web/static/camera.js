// Pinhole camera in the ultrasound frame: a line-by-line port of echoguide.render.camera / stereo,
// so the browser's ray caster and overlays use exactly the CPU reference's camera model.
//
// Conventions (as in Python): positions in mm, us frame; images indexed [row, col], row 0 at the top;
// pixel (col, row) has its centre at continuous coordinates (col + 0.5, row + 0.5), and project()
// returns [col, row] such that the centre of pixel (c, r) projects to exactly (c, r).
// forward = normalize(lookAt - eye), right = normalize(forward x up), trueUp = right x forward.

export const US_UP = [0, 0, -1];

export const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
export const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
export const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
export const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
export const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
export const norm = (a) => Math.hypot(a[0], a[1], a[2]);
export const normalize = (a) => scale(a, 1 / norm(a));

export class Camera {
  constructor({ eye, lookAt, up = US_UP, fovYDeg = 30, width = 640, height = 480 }) {
    this.eye = eye.slice();
    this.lookAt = lookAt.slice();
    this.up = up.slice();
    this.fovYDeg = fovYDeg;
    this.width = width;
    this.height = height;
    this.forward = normalize(sub(lookAt, eye));
    this.right = normalize(cross(this.forward, up));
    this.trueUp = cross(this.right, this.forward);
    this.distance = norm(sub(lookAt, eye));
    this.tanHalfFov = Math.tan((fovYDeg * Math.PI) / 180 / 2);
  }

  with(changes) {
    return new Camera({ eye: this.eye, lookAt: this.lookAt, up: this.up, fovYDeg: this.fovYDeg,
                        width: this.width, height: this.height, ...changes });
  }

  /** Camera.orbit: eye = c + d (cos(el)(sin(az) x + cos(az) y) - sin(el) z), up -z. */
  static orbit(center, distance, azimuthDeg = 0, elevationDeg = 0, { width = 640, height = 480, fovYDeg = 30 } = {}) {
    const az = (azimuthDeg * Math.PI) / 180;
    const el = (elevationDeg * Math.PI) / 180;
    const dir = [Math.cos(el) * Math.sin(az), Math.cos(el) * Math.cos(az), -Math.sin(el)];
    return new Camera({ eye: add(center, scale(dir, distance)), lookAt: center.slice(), up: US_UP, fovYDeg, width, height });
  }

  /** Camera.for_volume: the orbit camera just far enough (times margin) to see the whole sampled box. */
  static forVolume(geom, { azimuthDeg = 20, elevationDeg = 10, width = 640, height = 480, fovYDeg = 30, margin = 1.08 } = {}) {
    const center = geom.centerMm;
    const probe = Camera.orbit(center, 1.0, azimuthDeg, elevationDeg, { width, height, fovYDeg });
    const tanV = probe.tanHalfFov;
    const tanH = (tanV * probe.width) / probe.height;
    let need = -Infinity;
    let back = -Infinity;
    for (const c of geom.cornersMm) {
      const rel = sub(c, center);
      const along = dot(rel, probe.forward);
      need = Math.max(need, Math.max(Math.abs(dot(rel, probe.right)) / tanH, Math.abs(dot(rel, probe.trueUp)) / tanV) - along);
      back = Math.max(back, -along);
    }
    const dist = margin * Math.max(need, back + 1.0, 1.0);
    return Camera.orbit(center, dist, azimuthDeg, elevationDeg, { width, height, fovYDeg });
  }

  /** project(): [col, row, depth_mm] of a point (mm, us frame); null at or behind the eye plane. */
  project(p) {
    const rel = sub(p, this.eye);
    const x = dot(rel, this.right);
    const y = dot(rel, this.trueUp);
    const z = dot(rel, this.forward);
    if (!(z > 1e-9)) return null;
    const t = this.tanHalfFov;
    const halfH = this.height / 2;
    return [(x / z / t) * halfH + this.width / 2 - 0.5, halfH - (y / z / t) * halfH - 0.5, norm(rel)];
  }

  toJSON() {
    return { eye_mm: this.eye, look_at_mm: this.lookAt, up: this.up, fov_y_deg: this.fovYDeg,
             width: this.width, height: this.height };
  }
}

/** stereo_angle_rad: alpha = 2 atan(eye_separation / 2 / viewing_distance). */
export function stereoAngleRad(viewingDistanceM = 0.5, eyeSeparationMm = 63) {
  return 2 * Math.atan(eyeSeparationMm / 2 / (1000 * viewingDistanceM));
}

/** stereo_cameras: the eye rotated about the look-at point by -/+ alpha/2 about screen-up (toe-in). */
export function stereoCameras(base, { viewingDistanceM = 0.5, eyeSeparationMm = 63 } = {}) {
  const half = stereoAngleRad(viewingDistanceM, eyeSeparationMm) / 2;
  const back = scale(base.forward, -Math.cos(half));
  const side = scale(base.right, Math.sin(half));
  const left = base.with({ eye: add(base.lookAt, scale(sub(back, side), base.distance)) });
  const right = base.with({ eye: add(base.lookAt, scale(add(back, side), base.distance)) });
  return [left, right];
}

/** Geometry helpers for a decoded volume header: affine, inverse, centre, corners, spacing. */
export function volumeGeometry(header) {
  const [nz, ny, nx] = header.shape;
  const A = header.us_from_ijk; // row-major 4x4
  const apply = (M, p) => [0, 1, 2].map((r) => M[r][0] * p[0] + M[r][1] * p[1] + M[r][2] * p[2] + M[r][3]);
  const inv = invertAffine(A);
  const corners = [];
  for (const i of [0, nx - 1]) for (const j of [0, ny - 1]) for (const k of [0, nz - 1]) corners.push(apply(A, [i, j, k]));
  const spacing = [0, 1, 2].map((c) => Math.hypot(A[0][c], A[1][c], A[2][c]));
  return {
    shape: [nz, ny, nx], dims: [nx, ny, nz], usFromIjk: A, ijkFromUs: inv,
    centerMm: apply(A, [(nx - 1) / 2, (ny - 1) / 2, (nz - 1) / 2]), cornersMm: corners, spacingMm: spacing,
    toUs: (p) => apply(A, p), toIjk: (p) => apply(inv, p),
    key: JSON.stringify([header.shape, A]),
  };
}

/** Inverse of a row-major rigid-with-scale affine 4x4 (general 3x3 inverse + translation). */
export function invertAffine(A) {
  const [a, b, c] = A[0], [d, e, f] = A[1], [g, h, i] = A[2];
  const det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g);
  const m = [
    [(e * i - f * h) / det, (c * h - b * i) / det, (b * f - c * e) / det],
    [(f * g - d * i) / det, (a * i - c * g) / det, (c * d - a * f) / det],
    [(d * h - e * g) / det, (b * g - a * h) / det, (a * e - b * d) / det],
  ];
  const t = [A[0][3], A[1][3], A[2][3]];
  const out = m.map((row) => [...row, -(row[0] * t[0] + row[1] * t[1] + row[2] * t[2])]);
  out.push([0, 0, 0, 1]);
  return out;
}
