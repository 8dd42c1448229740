"""numba kernels of the ultrasound simulator (plain-numpy reference in ``_reference.py``).

All kernels work on an axis-aligned voxel grid given by ``origin`` (3,) and
``spacing`` (3,) in mm, accumulate a complex64 echo field ``echo`` of shape
(nz, ny, nx), and sample a periodic complex speckle ``field`` whose axis
lengths are powers of two (indices wrap with a bit mask). Kernels trust their
inputs; :mod:`echoguide.sim.simulator` validates and packs them.

Packed layouts are documented in ``simulator.py`` next to the packing code.
"""

from __future__ import annotations

import math

import numba
from numba import prange

_OPTS = dict(cache=True, nogil=True, fastmath=True, error_model="numpy")


@numba.njit(inline="always", **_OPTS)
def _trilinear(field, fk, fj, fi):
    """Trilinear sample of the periodic complex field at fractional index (fk, fj, fi)."""
    mz, my, mx = field.shape[0] - 1, field.shape[1] - 1, field.shape[2] - 1
    k0f = math.floor(fk)
    j0f = math.floor(fj)
    i0f = math.floor(fi)
    wk = fk - k0f
    wj = fj - j0f
    wi = fi - i0f
    k0 = int(k0f) & mz
    j0 = int(j0f) & my
    i0 = int(i0f) & mx
    k1 = (k0 + 1) & mz
    j1 = (j0 + 1) & my
    i1 = (i0 + 1) & mx
    c00 = field[k0, j0, i0] * (1 - wi) + field[k0, j0, i1] * wi
    c01 = field[k0, j1, i0] * (1 - wi) + field[k0, j1, i1] * wi
    c10 = field[k1, j0, i0] * (1 - wi) + field[k1, j0, i1] * wi
    c11 = field[k1, j1, i0] * (1 - wi) + field[k1, j1, i1] * wi
    c0 = c00 * (1 - wj) + c01 * wj
    c1 = c10 * (1 - wj) + c11 * wj
    return c0 * (1 - wk) + c1 * wk


@numba.njit(inline="always", **_OPTS)
def _smoothstep(x):
    """0 for x <= 0, 1 for x >= 1, C1-smooth between."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return x * x * (3.0 - 2.0 * x)


@numba.njit(inline="always", **_OPTS)
def _primitive_sdf(ptype, qx, qy, qz, a, b, c, thick):
    """Signed distance (mm, negative inside) of a tissue primitive in local coordinates."""
    if ptype == 0 or ptype == 4:  # ellipsoid of semi-axes (a, b, c); shell of wall `thick`
        rho = math.sqrt((qx / a) ** 2 + (qy / b) ** 2 + (qz / c) ** 2)
        grad = math.sqrt((qx / (a * a)) ** 2 + (qy / (b * b)) ** 2 + (qz / (c * c)) ** 2)
        d = (rho - 1.0) * rho / max(grad, 1e-9)
        if ptype == 4:
            return d
        return abs(d) - 0.5 * thick
    if ptype == 1:  # torus in the local xy-plane: major radius a, minor radius b
        rxy = math.sqrt(qx * qx + qy * qy)
        return math.sqrt((rxy - a) ** 2 + qz * qz) - b
    if ptype == 2:  # box of half sizes (a, b, c)
        dx = abs(qx) - a
        dy = abs(qy) - b
        dz = abs(qz) - c
        out = math.sqrt(max(dx, 0.0) ** 2 + max(dy, 0.0) ** 2 + max(dz, 0.0) ** 2)
        return out + min(max(dx, max(dy, dz)), 0.0)
    # ptype 3: half-space below the local plane z = 0 (z > 0 inside)
    return -qz


# Tissue primitive rows (float64, length PRIM_LEN):
#   0 type (0 ellipsoidal shell, 1 torus, 2 box, 3 half-space z > 0, 4 solid ellipsoid)
#   1-3 centre (mm, us)   4-12 local_from_us rotation, row-major
#   13-15 size (a, b, c)  16 thickness  17 echogenicity  18 edge width (mm)
#   19-21 material scale  22-24 field anchor (mm)  25-27 field index offset
#   28 clip: only local z below this counts (soft over the edge width); +inf for none
PRIM_LEN = 29


_BLOCK = 4  # tissue voxels are visited in blocks of _BLOCK**3, skipped when provably empty


@numba.njit(parallel=True, **_OPTS)
def tissue_pass(echo, prims, boxes, field, origin, spacing):
    """Add the speckle echo of each tissue primitive within its voxel bounding box.

    The speckle is sampled at the material point ``q * scale + anchor`` (q the
    local coordinates), so it moves, turns and stretches with the primitive.
    ``boxes`` (n, 6) int64 rows: k0, k1, j0, j1, i0, i1 (half-open).

    The box is walked in blocks of ``_BLOCK`` voxels per axis; a block whose
    centre is farther from the primitive's surface than 1.5 times its
    half-diagonal plus the soft edge contributes nothing and is skipped (the
    signed distances are 1-Lipschitz, or nearly so for the ellipsoid
    approximation, hence the 1.5 margin).
    """
    # Every primitive parameter is read into a local first: the loop's stores into ``echo`` could
    # alias ``prims`` as far as the compiler knows, which otherwise reloads them (and redoes their
    # divisions) for every voxel; same output, ~17 % faster on the demo's heart.
    half_diag = 0.5 * _BLOCK * math.sqrt(spacing[0] ** 2 + spacing[1] ** 2 + spacing[2] ** 2)
    ox, oy, oz = origin[0], origin[1], origin[2]
    sx, sy, sz = spacing[0], spacing[1], spacing[2]
    nz = echo.shape[0]
    nbk = (nz + _BLOCK - 1) // _BLOCK
    for bk in prange(nbk):
        kb0 = bk * _BLOCK
        for p in range(prims.shape[0]):
            k0 = max(kb0, boxes[p, 0])
            k1 = min(kb0 + _BLOCK, boxes[p, 1])
            if k0 >= k1:
                continue
            jlo, jhi, ilo, ihi = boxes[p, 2], boxes[p, 3], boxes[p, 4], boxes[p, 5]
            ptype = int(prims[p, 0])
            cx, cy, cz = prims[p, 1], prims[p, 2], prims[p, 3]
            r00, r01, r02 = prims[p, 4], prims[p, 5], prims[p, 6]
            r10, r11, r12 = prims[p, 7], prims[p, 8], prims[p, 9]
            r20, r21, r22 = prims[p, 10], prims[p, 11], prims[p, 12]
            a, b, c, thick = prims[p, 13], prims[p, 14], prims[p, 15], prims[p, 16]
            amp, edge = prims[p, 17], prims[p, 18]
            scale_x, scale_y, scale_z = prims[p, 19], prims[p, 20], prims[p, 21]
            anchor_x, anchor_y, anchor_z = prims[p, 22], prims[p, 23], prims[p, 24]
            off_i, off_j, off_k = prims[p, 25], prims[p, 26], prims[p, 27]
            clip = prims[p, 28]
            for jb0 in range(jlo, jhi, _BLOCK):
                j1 = min(jb0 + _BLOCK, jhi)
                for ib0 in range(ilo, ihi, _BLOCK):
                    i1 = min(ib0 + _BLOCK, ihi)
                    # block centre test
                    x = ox + 0.5 * (ib0 + i1 - 1) * sx - cx
                    y = oy + 0.5 * (jb0 + j1 - 1) * sy - cy
                    z = oz + 0.5 * (k0 + k1 - 1) * sz - cz
                    qx = r00 * x + r01 * y + r02 * z
                    qy = r10 * x + r11 * y + r12 * z
                    qz = r20 * x + r21 * y + r22 * z
                    dc = _primitive_sdf(ptype, qx, qy, qz, a, b, c, thick)
                    if dc - 1.5 * half_diag > 0.5 * edge:
                        continue
                    if qz - 1.5 * half_diag > clip + 0.5 * edge:
                        continue
                    for k in range(k0, k1):
                        vz = oz + k * sz - cz
                        for j in range(jb0, j1):
                            vy = oy + j * sy - cy
                            for i in range(ib0, i1):
                                vx = ox + i * sx - cx
                                qx = r00 * vx + r01 * vy + r02 * vz
                                qy = r10 * vx + r11 * vy + r12 * vz
                                qz = r20 * vx + r21 * vy + r22 * vz
                                d = _primitive_sdf(ptype, qx, qy, qz, a, b, c, thick)
                                w = amp * _smoothstep(0.5 - d / edge) * _smoothstep(0.5 + (clip - qz) / edge)
                                if w <= 1e-6:
                                    continue
                                fi = (qx * scale_x + anchor_x - ox) / sx + off_i
                                fj = (qy * scale_y + anchor_y - oy) / sy + off_j
                                fk = (qz * scale_z + anchor_z - oz) / sz + off_k
                                echo[k, j, i] += w * _trilinear(field, fk, fj, fi)


@numba.njit(parallel=True, **_OPTS)
def decorrelated_pass(echo, field, amplitude, offsets):
    """Add ``amplitude[k]`` times the field shifted by integer ``offsets`` (3,) (k, j, i).

    Used for echoes that decorrelate from frame to frame (flowing blood).
    """
    nz, ny, nx = echo.shape
    mz, my, mx = field.shape[0] - 1, field.shape[1] - 1, field.shape[2] - 1
    oi = offsets[2]  # a local: stores into ``echo`` might alias ``offsets`` for the compiler
    for k in prange(nz):
        a = amplitude[k]
        if a == 0.0:
            continue
        kk = (k + offsets[0]) & mz
        for j in range(ny):
            jj = (j + offsets[1]) & my
            for i in range(nx):
                echo[k, j, i] += a * field[kk, jj, (i + oi) & mx]


# Instrument parameter vector (float64, length INSTR_LEN):
#   0-2 tip  3-5 direction d (tip -> handle)  6-8 instrument x axis  9-11 y axis
#   12 radius  13 length  14-21 material (Material.as_array)
#   22 has markers  23 ring 1 offset  24 ring 2 offset  25 helix start  26 helix pitch
#   27 marker band width  28 marker height  29 marker amplitude (lambert)
#   30-32 texture field index offset
INSTR_LEN = 33


@numba.njit(inline="always", **_OPTS)
def _beam(x, y, z, radial):
    """Unit beam direction (away from the transducer) at a point."""
    if radial:
        n = math.sqrt(x * x + y * y + z * z)
        if n < 1e-9:
            return 0.0, 0.0, 1.0
        return x / n, y / n, z / n
    return 0.0, 0.0, 1.0


@numba.njit(inline="always", **_OPTS)
def _lobe_response(m, cosang):
    """Material surface response split into (coherent, speckled) amplitudes."""
    c = min(max(cosang, 0.0), 1.0)
    ang = math.acos(c)
    coh = m[0] * math.exp(-0.5 * (ang / m[1]) ** 2)
    spk = m[2] * math.exp(-0.5 * (ang / m[3]) ** 2) + m[4] * c
    return coh, spk


@numba.njit(inline="always", **_OPTS)
def _cylinder_response(m, cn, bd_axis, lat_rad):
    """Lobe amplitudes (coherent, speckled) on a cylinder's side, beam-width aware.

    ``cn`` is cos(incidence) between the surface normal and the direction to
    the probe, ``bd_axis`` the component of that direction along the shaft.
    The incidence splits into a tilt along the shaft and an azimuth around
    it. Along the shaft the lobes keep their width (a tilted shaft has no
    normal facing the probe anywhere). Around it, the beam is ``lat_rad``
    wide as seen from the axis (lateral PSF / radius): a narrow specular
    strip is smeared over that width, with its energy kept, instead of
    looking as thin as the strip.
    """
    tilt = math.asin(min(max(bd_axis, -1.0), 1.0))
    ca = cn / math.sqrt(max(1.0 - bd_axis * bd_axis, 1e-12))
    az = math.acos(min(max(ca, -1.0), 1.0))
    ws = math.sqrt(m[1] * m[1] + lat_rad * lat_rad)
    wr = math.sqrt(m[3] * m[3] + lat_rad * lat_rad)
    coh = m[0] * (m[1] / ws) * math.exp(-0.5 * ((tilt / m[1]) ** 2 + (az / ws) ** 2))
    spk = m[2] * (m[3] / wr) * math.exp(-0.5 * ((tilt / m[3]) ** 2 + (az / wr) ** 2)) + m[4] * max(cn, 0.0)
    return coh, spk


@numba.njit(inline="always", **_OPTS)
def _marker_bump(s, alpha, ip):
    """Marker coverage in [0, 1] at shaft offset s (mm) and azimuth alpha (rad, in [0, 2 pi))."""
    if ip[22] == 0.0:
        return 0.0
    hw = 0.5 * ip[27]
    b = 0.0
    for r in (ip[23], ip[24]):
        u = (s - r) / hw
        if abs(u) < 1.0:
            b = max(b, 1.0 - u * u)
    sh = ip[25] + ip[26] * alpha / (2.0 * math.pi)
    u = (s - sh) / hw
    if abs(u) < 1.0:
        b = max(b, 1.0 - u * u)
    return b


@numba.njit(parallel=True, **_OPTS)
def instrument_pass(echo, ip, box, field, origin, spacing, sig_ax, sig_lat, radial):
    """Shadow the echo behind the shaft, then add the shaft's own echo and its comet tail.

    For every voxel of ``box`` (k0, k1, j0, j1, i0, i1):
    - the beam from the transducer (radial from the origin, or vertical) is
      intersected with the shaft cylinder; deeper voxels are multiplied by the
      material's transmission (soft edge over the lateral PSF width), and
      metals add reverberation echoes spaced by the chord through the shaft;
    - the leading (front-facing) surface returns the material's angular
      response, spread across the surface by the PSF width along its normal,
      coherent for the specular lobe and speckled for the diffuse lobes;
      marker bumps (rings and helix) raise the radius and add foam echoes.
    ``sig_lat`` (nz,) is the lateral PSF sigma per depth slice.
    """
    tx, ty, tz = ip[0], ip[1], ip[2]
    dx, dy, dz = ip[3], ip[4], ip[5]
    R = ip[12]
    L = ip[13]
    mat = ip[14:22]
    trans = mat[5]
    rev = mat[6]
    rdecay = mat[7]
    height = ip[28]
    mamp = ip[29]
    # locals, not array reads, in the voxel loop: its stores into ``echo`` might alias them
    ux, uy, uz = ip[6], ip[7], ip[8]
    vx_, vy_, vz_ = ip[9], ip[10], ip[11]
    tex_i, tex_j, tex_k = ip[30], ip[31], ip[32]
    org_x, org_y, org_z = origin[0], origin[1], origin[2]
    sx, sy, sz = spacing[0], spacing[1], spacing[2]
    i_lo, i_hi = box[4], box[5]
    for k in prange(box[0], box[1]):
        z = org_z + k * sz
        sl = sig_lat[k]
        for j in range(box[2], box[3]):
            y = org_y + j * sy
            for i in range(i_lo, i_hi):
                x = org_x + i * sx
                bx, by, bz = _beam(x, y, z, radial)
                # --- shadow and reverberation: beam ray o + t b (o = apex or column top)
                if radial:
                    ox, oy, oz = 0.0, 0.0, 0.0
                else:
                    ox, oy, oz = x, y, 0.0
                tp = (x - ox) * bx + (y - oy) * by + (z - oz) * bz  # voxel's distance along ray
                wx, wy, wz = ox - tx, oy - ty, oz - tz
                bd = bx * dx + by * dy + bz * dz
                den = 1.0 - bd * bd
                wb = wx * bx + wy * by + wz * bz
                wd = wx * dx + wy * dy + wz * dz
                if den > 1e-9:
                    tr = (bd * wd - wb) / den
                    sa = (wd - bd * wb) / den
                else:
                    tr = -wb
                    sa = wd
                cx = ox + tr * bx - (tx + sa * dx)
                cy = oy + tr * by - (ty + sa * dy)
                cz = oz + tr * bz - (tz + sa * dz)
                delta = math.sqrt(cx * cx + cy * cy + cz * cz)
                cur = echo[k, j, i]
                if delta < R + 2.0 * sl and sa >= 0.0 and sa <= L:
                    half = math.sqrt(max(R * R - delta * delta, 0.0)) / math.sqrt(max(den, 1e-6))
                    t_in = tr - half
                    if tp > t_in:
                        lateral = _smoothstep((R + 2.0 * sl - delta) / (2.0 * sl))
                        depthw = _smoothstep((tp - t_in) / (2.0 * sig_ax) + 0.5)
                        cur = cur * (1.0 - (1.0 - trans) * lateral * depthw)
                        if rev > 0.0 and delta < R:
                            chord = max(2.0 * half, 2.0 * sig_ax)
                            # strength of the echo at the entry point sets the energy in the tail
                            ex = ox + t_in * bx - tx
                            ey = oy + t_in * by - ty
                            ez = oz + t_in * bz - tz
                            es = ex * dx + ey * dy + ez * dz
                            nx_ = ex - es * dx
                            ny_ = ey - es * dy
                            nz_ = ez - es * dz
                            nn = math.sqrt(nx_ * nx_ + ny_ * ny_ + nz_ * nz_)
                            if nn > 1e-9:
                                ce = -(nx_ * bx + ny_ * by + nz_ * bz) / nn
                                coh, spk = _lobe_response(mat, ce)
                                tail = 0.0
                                a = rev
                                dt = tp - t_in
                                for n in range(1, 7):
                                    u = (dt - n * chord) / sig_ax
                                    if abs(u) < 4.0:
                                        tail += a * math.exp(-0.5 * u * u)
                                    a *= rdecay
                                cur += (coh + spk) * tail
                # --- the shaft's leading surface
                vx, vy, vz = x - tx, y - ty, z - tz
                s = vx * dx + vy * dy + vz * dz
                rx, ry, rz = vx - s * dx, vy - s * dy, vz - s * dz
                rho = math.sqrt(rx * rx + ry * ry + rz * rz)
                if s > -4.0 * sl and s < L and rho < R + height + 4.0 * sl:
                    lx = rx * ux + ry * uy + rz * uz
                    ly = rx * vx_ + ry * vy_ + rz * vz_
                    alpha = math.atan2(ly, lx)
                    if alpha < 0.0:
                        alpha += 2.0 * math.pi
                    bump = _marker_bump(s, alpha, ip)
                    rs = R + height * bump
                    if s >= 0.0:
                        dist = rho - rs
                        if rho > 1e-9:
                            cn = -(rx * bx + ry * by + rz * bz) / rho
                        else:
                            cn = 0.0
                    else:  # beyond the tip: distance to the flat end disc, normal -d
                        dist = math.sqrt(s * s + max(rho - rs, 0.0) ** 2)
                        cn = bx * dx + by * dy + bz * dz
                    if cn > 0.0:
                        sn2 = (sig_ax * cn) ** 2 + sl * sl * (1.0 - cn * cn)
                        g = math.exp(-0.5 * dist * dist / sn2)
                        if g > 1e-4:
                            if s >= 0.0:
                                coh, spk = _cylinder_response(mat, cn, -(bx * dx + by * dy + bz * dz), sl / rs)
                            else:
                                coh, spk = _lobe_response(mat, cn)
                            # markers: a strong echo, partly coherent (the bumps' crests)
                            coh += 0.6 * mamp * bump * cn
                            spk += 0.4 * mamp * bump * cn
                            tex = _trilinear(field, s / sz + tex_k, ly / sy + tex_j, lx / sx + tex_i)
                            cur += g * (coh + spk * tex)
                echo[k, j, i] = cur


# String rows (float64, length STRING_LEN): 0-2 centre, 3-5 unit direction, 6 half length,
#   7 radius, 8 echogenicity, 9-11 texture field index offset
STRING_LEN = 12


@numba.njit(parallel=True, **_OPTS)
def strings_pass(echo, strings, boxes, field, origin, spacing, sig_ax, sig_lat, sig_el, radial):
    """Add the echo of thin strings (the X target): the PSF cross-section around each segment.

    A string thinner than the PSF returns the PSF's cross-section: Gaussian in
    the axial distance (sigma_ax) and the lateral / elevation distances
    (sigma_lat, sigma_el), widened by the string radius, with speckle along
    the string (a line of rough scatterers).
    """
    nz = echo.shape[0]
    for k in prange(nz):
        z = origin[2] + k * spacing[2]
        sl2 = sig_lat[k] ** 2
        se2 = sig_el[k] ** 2
        for p in range(strings.shape[0]):
            if k < boxes[p, 0] or k >= boxes[p, 1]:
                continue
            st = strings[p]
            r2 = st[7] ** 2
            for j in range(boxes[p, 2], boxes[p, 3]):
                y = origin[1] + j * spacing[1]
                for i in range(boxes[p, 4], boxes[p, 5]):
                    x = origin[0] + i * spacing[0]
                    vx, vy, vz = x - st[0], y - st[1], z - st[2]
                    t = vx * st[3] + vy * st[4] + vz * st[5]
                    t = min(max(t, -st[6]), st[6])
                    wx, wy, wz = vx - t * st[3], vy - t * st[4], vz - t * st[5]
                    bx, by, bz = _beam(x, y, z, radial)
                    wa = wx * bx + wy * by + wz * bz
                    lx, ly = wx - wa * bx, wy - wa * by
                    e = 0.5 * (wa * wa / (sig_ax * sig_ax + r2) + lx * lx / (sl2 + r2) + ly * ly / (se2 + r2))
                    if e > 9.0:
                        continue
                    tex = _trilinear(field, st[11], st[10], t / spacing[0] + st[9])
                    echo[k, j, i] += st[8] * math.exp(-e) * (0.5 + tex)


@numba.njit(parallel=True, **_OPTS)
def power_pass(power, echo, field, att, tgc, noise_level, noise_offsets):
    """Echo power after attenuation, electronic noise (added before TGC) and TGC, as float32."""
    nz, ny, nx = echo.shape
    mz, my, mx = field.shape[0] - 1, field.shape[1] - 1, field.shape[2] - 1
    oi = noise_offsets[2]  # a local: stores into ``power`` might alias it for the compiler
    for k in prange(nz):
        a = att[k]
        g2 = tgc[k] * tgc[k]
        kk = (k + noise_offsets[0]) & mz
        for j in range(ny):
            jj = (j + noise_offsets[1]) & my
            for i in range(nx):
                v = echo[k, j, i] * a + noise_level * field[kk, jj, (i + oi) & mx]
                power[k, j, i] = (v.real * v.real + v.imag * v.imag) * g2


@numba.njit(parallel=True, **_OPTS)
def compress_pass(out, power_bits, lut, fov):
    """Log compression by table: ``out = lut[bits >> 15]`` (``power_bits``: the float32 power as uint32).

    The top 16 bits of a non-negative float32 are its exponent and 7 mantissa
    bits, so the table resolves the power to 2**-8 relative (< 0.02 dB); a
    log10 per voxel would cost more than all the rest. ``fov`` (nz, ny, nx)
    bool zeroes voxels outside the scanned pyramid, or has shape (1, 1, 1).
    """
    nz, ny, nx = out.shape
    use_fov = fov.shape[0] == nz
    for k in prange(nz):
        for j in range(ny):
            for i in range(nx):
                if use_fov and not fov[k, j, i]:
                    out[k, j, i] = 0
                else:
                    out[k, j, i] = lut[power_bits[k, j, i] >> 15]
