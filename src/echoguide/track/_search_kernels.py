"""numba kernels of the line searches (numpy / Python references in ``search.py`` and ``instrument.py``).

These replace per-row numpy calls on small arrays in the trackers' steady
state. They are compiled without ``fastmath`` and sum in numpy's order
(:func:`_numpy_sum`) so that they agree with their references bit for bit.
Kernels trust their inputs.
"""

from __future__ import annotations

import numba
import numpy as np

_OPTS = dict(cache=True, nogil=True, error_model="numpy")


@numba.njit(inline="always", **_OPTS)
def _numpy_sum(x, n):
    """``np.sum`` of the contiguous ``x[:n]`` in numpy's own (pairwise, 8-way unrolled) order, n <= 128."""
    if n < 8:
        acc = 0.0
        for i in range(n):
            acc += x[i]
        return acc
    r0, r1, r2, r3, r4, r5, r6, r7 = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]
    i = 8
    while i < n - (n % 8):
        r0 += x[i]
        r1 += x[i + 1]
        r2 += x[i + 2]
        r3 += x[i + 3]
        r4 += x[i + 4]
        r5 += x[i + 5]
        r6 += x[i + 6]
        r7 += x[i + 7]
        i += 8
    acc = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        acc += x[i]
        i += 1
    return acc


@numba.njit(**_OPTS)
def ridge_centres(img, a, b, leading_peak):
    """Ridge centre on each cross-section of ``img`` (n, na, nb): see ``search.ridge_centres_numpy``.

    ``leading_peak`` < 0 stands for None. Returns (ac (n,), bc (n,), peak (n,), ok (n,) bool).
    """
    n, na, nb = img.shape
    ac = np.zeros(n)
    bc = np.zeros(n)
    peak = np.zeros(n)
    ok = np.zeros(n, dtype=np.bool_)
    prof_w = np.empty(nb)
    wts = np.empty(nb)
    wb = np.empty(nb)
    for r in range(n):
        # profile across (w): the brightest sample over u of each column
        for jb in range(nb):
            m = img[r, 0, jb]
            for ia in range(1, na):
                if img[r, ia, jb] > m:
                    m = img[r, ia, jb]
            prof_w[jb] = m
        pk = prof_w[0]
        for jb in range(1, nb):
            if prof_w[jb] > pk:
                pk = prof_w[jb]
        half = 0.5 * pk
        for jb in range(nb):
            v = prof_w[jb] - half
            wts[jb] = v if v > 0.0 else 0.0
            wb[jb] = wts[jb] * b[jb]
        sw = _numpy_sum(wts, nb)
        peak[r] = pk
        good = sw > 0 and pk > 0
        ok[r] = good
        c = _numpy_sum(wb, nb) / sw if good else 0.0
        bc[r] = c
        col = int(np.rint((c - b[0]) / 0.25))
        col = min(max(col, 0), nb - 1)
        # profile along u in that column: the brightest (or the leading) peak, parabolic sub-pixel
        iu = 0
        top = img[r, 0, col]
        for ia in range(1, na):
            if img[r, ia, col] > top:
                top = img[r, ia, col]
                iu = ia
        if leading_peak >= 0.0:
            lim = leading_peak * top
            for ia in range(na - 2, 0, -1):
                f = img[r, ia, col]
                if f >= img[r, ia - 1, col] and f >= img[r, ia + 1, col] and f >= lim:
                    iu = ia
                    break
        iu = min(max(iu, 1), na - 2)
        fm = img[r, iu - 1, col]
        f0 = img[r, iu, col]
        fp = img[r, iu + 1, col]
        den = fm - 2 * f0 + fp
        du = 0.0
        if den < 0:
            du = min(max(0.5 * (fm - fp) / den, -0.5), 0.5)
        ac[r] = a[iu] + du * 0.2
    return ac, bc, peak, ok


@numba.njit(**_OPTS)
def extent_walk(ridge, q, inside, q_thr, c0, sign, gap, bridge, resume):
    """Follow the shaft's ridge from ``c0`` in direction ``sign``: see ``instrument._extent_walk_python``.

    Returns (last ridge index, left the field inside bright tissue, last ridge index before the
    first bridged stretch).
    """
    n = ridge.shape[0]
    i, last_bright, dark, masked, firm = c0, c0, 0, 0, -1
    while 0 <= i < n and inside[i]:
        go_on = False
        if ridge[i]:
            if dark == 0 and masked == 0:
                go_on = True
            else:
                # after a bridged stretch the ridge must resume (mostly ridge, or up to the field's edge)
                j = i + sign * max(resume, abs(i - last_bright) - 1)
                lo, hi = (i, min(j, n)) if sign > 0 else (max(j + 1, 0), i + 1)
                n_in = 0
                n_ridge = 0
                for t in range(lo, hi):
                    n_in += inside[t]
                    n_ridge += ridge[t]
                go_on = n_in < 4 or n_ridge >= 0.6 * n_in
        if go_on:
            last_bright, dark, masked = i, 0, 0
        elif q[i] >= q_thr:
            firm = last_bright if firm < 0 else firm
            masked += 1
            if masked > bridge:
                return last_bright, False, firm
        else:
            firm = last_bright if firm < 0 else firm
            dark += 1
            if dark > gap:
                return last_bright, False, firm
        i += sign
    return last_bright, masked > 0, (last_bright if firm < 0 else firm)


@numba.njit(**_OPTS)
def string_extent(ridge, inside, thr, c0, edge, step_mm):
    """Length (mm) of a string's ridge through ``c0``, inf at the field's edge: see
    ``target._string_extent_python``."""
    n = ridge.shape[0]
    length = 0.0
    for sign in (-1, 1):
        i, dark, last = c0, 0, c0
        while 0 <= i < n and inside[i]:
            if ridge[i] >= thr:
                last, dark = i, 0
            elif abs(i - c0) > 3:
                dark += 1
                if dark > 6:
                    break
            i += sign
        j = last + sign * edge
        if j < 0 or j >= n or not inside[j]:
            return np.inf
        length += abs(last - c0) * step_mm
    return length
