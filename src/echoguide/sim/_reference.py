"""Plain-numpy reference implementations of the simulator kernels in ``_kernels.py``.

Same signatures and packed layouts; vectorised over each bounding box instead
of looping over voxels. Slow, used to test the numba kernels.
"""

from __future__ import annotations

import numpy as np


def _grid(box, origin, spacing):
    k0, k1, j0, j1, i0, i1 = (int(v) for v in box)
    z = origin[2] + spacing[2] * np.arange(k0, k1)
    y = origin[1] + spacing[1] * np.arange(j0, j1)
    x = origin[0] + spacing[0] * np.arange(i0, i1)
    zz, yy, xx = np.meshgrid(z, y, x, indexing="ij")
    sl = (slice(k0, k1), slice(j0, j1), slice(i0, i1))
    return xx, yy, zz, sl


def trilinear(field, fk, fj, fi):
    """Trilinear sample of the periodic complex field at fractional indices (arrays)."""
    shape = field.shape
    k0 = np.floor(fk)
    j0 = np.floor(fj)
    i0 = np.floor(fi)
    wk, wj, wi = fk - k0, fj - j0, fi - i0
    k0 = k0.astype(np.int64) % shape[0]
    j0 = j0.astype(np.int64) % shape[1]
    i0 = i0.astype(np.int64) % shape[2]
    k1, j1, i1 = (k0 + 1) % shape[0], (j0 + 1) % shape[1], (i0 + 1) % shape[2]
    out = 0
    for kk, ak in ((k0, 1 - wk), (k1, wk)):
        for jj, aj in ((j0, 1 - wj), (j1, wj)):
            for ii, ai in ((i0, 1 - wi), (i1, wi)):
                out = out + field[kk, jj, ii] * (ak * aj * ai)
    return out


def smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def primitive_sdf(ptype, qx, qy, qz, a, b, c, thick):
    if ptype in (0, 4):
        rho = np.sqrt((qx / a) ** 2 + (qy / b) ** 2 + (qz / c) ** 2)
        grad = np.sqrt((qx / a**2) ** 2 + (qy / b**2) ** 2 + (qz / c**2) ** 2)
        d = (rho - 1.0) * rho / np.maximum(grad, 1e-9)
        return d if ptype == 4 else np.abs(d) - 0.5 * thick
    if ptype == 1:
        return np.sqrt((np.hypot(qx, qy) - a) ** 2 + qz**2) - b
    if ptype == 2:
        dx, dy, dz = np.abs(qx) - a, np.abs(qy) - b, np.abs(qz) - c
        out = np.sqrt(np.maximum(dx, 0) ** 2 + np.maximum(dy, 0) ** 2 + np.maximum(dz, 0) ** 2)
        return out + np.minimum(np.maximum(dx, np.maximum(dy, dz)), 0.0)
    return -qz


def tissue_pass(echo, prims, boxes, field, origin, spacing):
    for pr, box in zip(prims, boxes):
        xx, yy, zz, sl = _grid(box, origin, spacing)
        if xx.size == 0:
            continue
        v = np.stack([xx - pr[1], yy - pr[2], zz - pr[3]], axis=-1)
        q = v @ pr[4:13].reshape(3, 3).T
        qx, qy, qz = q[..., 0], q[..., 1], q[..., 2]
        d = primitive_sdf(int(pr[0]), qx, qy, qz, pr[13], pr[14], pr[15], pr[16])
        w = pr[17] * smoothstep(0.5 - d / pr[18]) * smoothstep(0.5 + (pr[28] - qz) / pr[18])
        w = np.where(w <= 1e-6, 0.0, w)
        fi = (qx * pr[19] + pr[22] - origin[0]) / spacing[0] + pr[25]
        fj = (qy * pr[20] + pr[23] - origin[1]) / spacing[1] + pr[26]
        fk = (qz * pr[21] + pr[24] - origin[2]) / spacing[2] + pr[27]
        echo[sl] += (w * trilinear(field, fk, fj, fi)).astype(np.complex64)


def decorrelated_pass(echo, field, amplitude, offsets):
    nz, ny, nx = echo.shape
    kk = (np.arange(nz) + offsets[0]) % field.shape[0]
    jj = (np.arange(ny) + offsets[1]) % field.shape[1]
    ii = (np.arange(nx) + offsets[2]) % field.shape[2]
    echo += amplitude[:, None, None] * field[np.ix_(kk, jj, ii)]


def _beam(xx, yy, zz, radial):
    if radial:
        n = np.sqrt(xx**2 + yy**2 + zz**2)
        n = np.where(n < 1e-9, 1.0, n)
        return xx / n, yy / n, zz / n
    return np.zeros_like(xx), np.zeros_like(xx), np.ones_like(xx)


def lobe_response(m, cosang):
    c = np.clip(cosang, 0.0, 1.0)
    ang = np.arccos(c)
    coh = m[0] * np.exp(-0.5 * (ang / m[1]) ** 2)
    spk = m[2] * np.exp(-0.5 * (ang / m[3]) ** 2) + m[4] * c
    return coh, spk


def cylinder_response(m, cn, bd_axis, lat_rad):
    tilt = np.arcsin(np.clip(bd_axis, -1.0, 1.0))
    ca = cn / np.sqrt(np.maximum(1.0 - bd_axis * bd_axis, 1e-12))
    az = np.arccos(np.clip(ca, -1.0, 1.0))
    ws = np.sqrt(m[1] ** 2 + lat_rad**2)
    wr = np.sqrt(m[3] ** 2 + lat_rad**2)
    coh = m[0] * (m[1] / ws) * np.exp(-0.5 * ((tilt / m[1]) ** 2 + (az / ws) ** 2))
    spk = m[2] * (m[3] / wr) * np.exp(-0.5 * ((tilt / m[3]) ** 2 + (az / wr) ** 2)) + m[4] * np.maximum(cn, 0.0)
    return coh, spk


def marker_bump(s, alpha, ip):
    if ip[22] == 0.0:
        return np.zeros_like(s)
    hw = 0.5 * ip[27]
    b = np.zeros_like(s)
    centres = [ip[23], ip[24], ip[25] + ip[26] * alpha / (2 * np.pi)]
    for c in centres:
        u = (s - c) / hw
        b = np.maximum(b, np.where(np.abs(u) < 1.0, 1.0 - u * u, 0.0))
    return b


def instrument_pass(echo, ip, box, field, origin, spacing, sig_ax, sig_lat, radial):
    xx, yy, zz, sl = _grid(box, origin, spacing)
    if xx.size == 0:
        return
    slat = sig_lat[int(box[0]):int(box[1])][:, None, None] * np.ones_like(xx)
    t = ip[0:3]
    d = ip[3:6]
    R, L = ip[12], ip[13]
    mat = ip[14:22]
    trans, rev, rdecay = mat[5], mat[6], mat[7]
    bx, by, bz = _beam(xx, yy, zz, radial)
    if radial:
        ox, oy, oz = np.zeros_like(xx), np.zeros_like(xx), np.zeros_like(xx)
    else:
        ox, oy, oz = xx, yy, np.zeros_like(xx)
    tp = (xx - ox) * bx + (yy - oy) * by + (zz - oz) * bz
    wx, wy, wz = ox - t[0], oy - t[1], oz - t[2]
    bd = bx * d[0] + by * d[1] + bz * d[2]
    den = 1.0 - bd * bd
    wb = wx * bx + wy * by + wz * bz
    wd = wx * d[0] + wy * d[1] + wz * d[2]
    ok = den > 1e-9
    safe = np.where(ok, den, 1.0)
    tr = np.where(ok, (bd * wd - wb) / safe, -wb)
    sa = np.where(ok, (wd - bd * wb) / safe, wd)
    cx = ox + tr * bx - (t[0] + sa * d[0])
    cy = oy + tr * by - (t[1] + sa * d[1])
    cz = oz + tr * bz - (t[2] + sa * d[2])
    delta = np.sqrt(cx**2 + cy**2 + cz**2)
    cur = echo[sl].astype(np.complex128)
    half = np.sqrt(np.maximum(R * R - delta**2, 0.0)) / np.sqrt(np.maximum(den, 1e-6))
    t_in = tr - half
    shadowed = (delta < R + 2.0 * slat) & (sa >= 0.0) & (sa <= L) & (tp > t_in)
    lateral = smoothstep((R + 2.0 * slat - delta) / (2.0 * slat))
    depthw = smoothstep((tp - t_in) / (2.0 * sig_ax) + 0.5)
    cur = np.where(shadowed, cur * (1.0 - (1.0 - trans) * lateral * depthw), cur)
    if rev > 0.0:
        ex = ox + t_in * bx - t[0]
        ey = oy + t_in * by - t[1]
        ez = oz + t_in * bz - t[2]
        es = ex * d[0] + ey * d[1] + ez * d[2]
        nx_, ny_, nz_ = ex - es * d[0], ey - es * d[1], ez - es * d[2]
        nn = np.sqrt(nx_**2 + ny_**2 + nz_**2)
        ce = -(nx_ * bx + ny_ * by + nz_ * bz) / np.where(nn > 1e-9, nn, 1.0)
        coh, spk = lobe_response(mat, ce)
        chord = np.maximum(2.0 * half, 2.0 * sig_ax)
        tail = np.zeros_like(xx)
        a = rev
        dt = tp - t_in
        for n in range(1, 7):
            u = (dt - n * chord) / sig_ax
            tail += np.where(np.abs(u) < 4.0, a * np.exp(-0.5 * u * u), 0.0)
            a *= rdecay
        cur = cur + np.where(shadowed & (delta < R) & (nn > 1e-9), (coh + spk) * tail, 0.0)
    vx, vy, vz = xx - t[0], yy - t[1], zz - t[2]
    s = vx * d[0] + vy * d[1] + vz * d[2]
    rx, ry, rz = vx - s * d[0], vy - s * d[1], vz - s * d[2]
    rho = np.sqrt(rx**2 + ry**2 + rz**2)
    near = (s > -4.0 * slat) & (s < L) & (rho < R + ip[28] + 4.0 * slat)
    lx = rx * ip[6] + ry * ip[7] + rz * ip[8]
    ly = rx * ip[9] + ry * ip[10] + rz * ip[11]
    alpha = np.mod(np.arctan2(ly, lx), 2 * np.pi)
    bump = marker_bump(s, alpha, ip)
    rs = R + ip[28] * bump
    side = s >= 0.0
    cn_side = np.where(rho > 1e-9, -(rx * bx + ry * by + rz * bz) / np.where(rho > 1e-9, rho, 1.0), 0.0)
    dist = np.where(side, rho - rs, np.sqrt(s * s + np.maximum(rho - rs, 0.0) ** 2))
    cn = np.where(side, cn_side, bx * d[0] + by * d[1] + bz * d[2])
    sn2 = (sig_ax * cn) ** 2 + slat**2 * (1.0 - cn * cn)
    g = np.exp(-0.5 * dist**2 / sn2)
    coh_cap, spk_cap = lobe_response(mat, cn)
    bd_axis = -(bx * d[0] + by * d[1] + bz * d[2])
    coh_side, spk_side = cylinder_response(mat, cn, bd_axis, slat / rs)
    coh = np.where(side, coh_side, coh_cap)
    spk = np.where(side, spk_side, spk_cap)
    coh = coh + 0.6 * ip[29] * bump * cn
    spk = spk + 0.4 * ip[29] * bump * cn
    tex = trilinear(field, s / spacing[2] + ip[32], ly / spacing[1] + ip[31], lx / spacing[0] + ip[30])
    add = near & (cn > 0.0) & (g > 1e-4)
    cur = cur + np.where(add, g * (coh + spk * tex), 0.0)
    echo[sl] = cur.astype(np.complex64)


def strings_pass(echo, strings, boxes, field, origin, spacing, sig_ax, sig_lat, sig_el, radial):
    for st, box in zip(strings, boxes):
        xx, yy, zz, sl = _grid(box, origin, spacing)
        if xx.size == 0:
            continue
        ks = slice(int(box[0]), int(box[1]))
        sl2 = (sig_lat[ks] ** 2)[:, None, None]
        se2 = (sig_el[ks] ** 2)[:, None, None]
        r2 = st[7] ** 2
        vx, vy, vz = xx - st[0], yy - st[1], zz - st[2]
        t = np.clip(vx * st[3] + vy * st[4] + vz * st[5], -st[6], st[6])
        wx, wy, wz = vx - t * st[3], vy - t * st[4], vz - t * st[5]
        bx, by, bz = _beam(xx, yy, zz, radial)
        wa = wx * bx + wy * by + wz * bz
        lx, ly = wx - wa * bx, wy - wa * by
        e = 0.5 * (wa**2 / (sig_ax**2 + r2) + lx**2 / (sl2 + r2) + ly**2 / (se2 + r2))
        tex = trilinear(field, np.full_like(t, st[11]), np.full_like(t, st[10]), t / spacing[0] + st[9])
        echo[sl] += np.where(e > 9.0, 0.0, st[8] * np.exp(-e) * (0.5 + tex)).astype(np.complex64)


def power_pass(power, echo, field, att, tgc, noise_level, noise_offsets):
    nz, ny, nx = echo.shape
    kk = (np.arange(nz) + noise_offsets[0]) % field.shape[0]
    jj = (np.arange(ny) + noise_offsets[1]) % field.shape[1]
    ii = (np.arange(nx) + noise_offsets[2]) % field.shape[2]
    v = echo.astype(np.complex128) * att[:, None, None] + noise_level * field[np.ix_(kk, jj, ii)]
    power[...] = np.abs(v) ** 2 * (tgc.astype(np.float64) ** 2)[:, None, None]


def compress(power, fov, gain_db, range_db):
    """Exact log compression of the power (the kernel's table bins it)."""
    with np.errstate(divide="ignore"):
        db = 10.0 * np.log10(power.astype(np.float64)) + gain_db
    grey = np.clip(np.rint(255.0 * (db + range_db) / range_db), 0, 255)
    grey = np.nan_to_num(grey, nan=0.0).astype(np.uint8)
    if fov.shape[0] == power.shape[0]:
        grey[~fov] = 0
    return grey
