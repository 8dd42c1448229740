"""Generate echoguide's physics validation set with pymust (SIMUS3 + DASMTX3), never echoguide.sim.

Each volume is simulated from first principles of linear acoustics as
implemented by MUST / pymust (Garcia, Comput Methods Programs Biomed 2022;
218:106726 and 220:106774): point scatterers in a homogeneous medium, a
planar matrix array, one diverging-wave transmit, the RF signals of every
element (SIMUS3: Fraunhofer sub-element radiation, frequency-domain pulse-echo
synthesis, attenuation), electronic noise, I/Q demodulation (RF2IQ),
delay-and-sum beamforming with a receive f-number (DASMTX3) directly onto the
Cartesian voxel grid (or only inside a pyramid for the sector volumes), a
depth-gain compensation and log compression to uint8.

What the Born (single-scattering) model lacks is added from physics, per
scatterer, before SIMUS3 runs (see README.md):

- acoustic shadowing: a scatterer whose straight path from the virtual
  source crosses the instrument is attenuated by the two-way transmission of
  a steel wall (-40 dB); the far side of the shaft is therefore dark;
- a diffuse (coated) surface: instrument surface scatterers have random
  amplitudes weighted by sqrt(cos(incidence)) (a Lambertian surface), on the
  part of the surface that faces the source only.

The ground truth of each volume (instrument tip and axis, roll, X target)
goes into a JSON sidecar beside the ``.nrrd`` volume; its format is the one
``echoguide validate`` reads (README.md of this folder and the project README).

Usage::

    pip install pymust
    python validation/physics/generate.py [--out validation/physics] [--jobs 2] [--only NAME ...]

The set is fully determined by this file: every scene has a fixed seed.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np

# ---------------------------------------------------------------------------------------------
# Probes (two matrix arrays of different centre frequency, aperture and receive f-number)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Probe:
    name: str
    fc_hz: float
    bandwidth_pct: float
    n_side: int  # n_side x n_side elements
    pitch_mm: float
    fnumber: float  # receive f-number (azimuth and elevation)

    @property
    def aperture_mm(self) -> float:
        return self.n_side * self.pitch_mm


PROBES = {
    # 3 MHz, 24 x 24 elements at 0.62 wavelength, 7.7 mm aperture, receive f-number 0.5
    "A": Probe("A", 3.0e6, 70.0, 24, 0.32, 0.5),
    # 4.5 MHz, 24 x 24 elements at 0.64 wavelength, 5.3 mm aperture, receive f-number 0.8, narrower band
    "B": Probe("B", 4.5e6, 55.0, 24, 0.22, 0.8),
}

C_M_S = 1540.0


# ---------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------

#: marker layout of the anchor driver (echoguide.markers.MarkerLayout defaults, thesis Fig. 3.3)
ANCHOR_MARKERS = {"ring_offsets_mm": [3.0, 8.0], "helix_start_mm": 11.0, "helix_pitch_mm": 10.0,
                  "band_width_mm": 1.2, "height_mm": 0.8}


@dataclass(frozen=True)
class Scene:
    name: str
    probe: str
    seed: int
    spacing_mm: tuple  # (sx, sy, sz)
    dynamic_range_db: float
    gain_db: float = 0.0  # display gain: 0 puts the brightest echo at full scale; > 0 saturates it
    fov: str = "linear"  # "linear" or "pyramid"
    half_angles_deg: tuple = (26.0, 20.0)  # pyramid: lateral (x-z) and elevation (y-z) half angles
    extent_mm: tuple = (42.0, 24.0)  # linear: x and y widths of the box
    z_range_mm: tuple = (10.0, 58.0)
    instrument: str | None = None  # "rod" or "anchor"
    tip_mm: tuple = (0.0, 0.0, 40.0)
    phi_deg: float = 0.0  # elevation of the shaft out of the x-y plane (Eq. 3.10)
    theta_deg: float = 0.0  # azimuth in the x-y plane (0: along x, out of the x-z plane otherwise)
    handle_up: bool = True  # the handle lies toward the probe (z decreasing) from the tip
    roll_deg: float = 0.0
    slab: bool = False  # tissue slab behind (deeper than) the instrument
    slab_depth_mm: float = 50.0
    wall: str | None = None  # None, "crossed" (the shaft pierces it), "beside" (parallel, near face 3 mm from the rim)
    leaflet: bool = False  # a thin bright tissue sheet (hard negative)
    target: bool = False
    target_mm: tuple = (0.0, 0.0, 42.0)
    target_rot_deg: tuple = (20.0, 10.0)  # in-plane rotation, tilt of the X's plane
    noise_db: float = -60.0  # RF noise rms relative to the largest element RF amplitude


def _scenes() -> list[Scene]:
    s = []
    spacings = [(0.6, 0.5, 0.45), (0.6, 0.7, 0.5), (0.8, 0.8, 0.6), (0.4, 0.5, 0.4), (0.7, 0.6, 0.8), (0.5, 0.8, 0.5)]
    drs = [40.0, 50.0, 60.0, 45.0, 55.0]
    k = 0

    def nxt():
        nonlocal k
        k += 1
        return spacings[k % len(spacings)], drs[k % len(drs)]

    # 5 mm coated rod, probe A, phi 0-60 in 10 degree steps; every other one above a tissue slab
    for i, phi in enumerate([0, 10, 20, 30, 40, 50, 60]):
        sp, dr = nxt()
        s.append(Scene(f"rod_A_phi{phi:02d}", "A", 100 + i, sp, dr, instrument="rod", phi_deg=phi,
                       tip_mm=(-8.0 + 0.05 * phi, 0.0, 34.0 + phi / 5), slab=(i % 2 == 1),
                       gain_db=(3.0 if i % 3 == 2 else 0.0)))
    # one out of plane (theta 20) and one with the handle away from the probe
    sp, dr = nxt()
    s.append(Scene("rod_A_phi20_theta20", "A", 120, sp, dr, instrument="rod", phi_deg=20, theta_deg=20,
                   tip_mm=(-7.0, 1.0, 38.0), slab=True))
    sp, dr = nxt()
    s.append(Scene("rod_A_phi30_down", "A", 121, sp, dr, instrument="rod", phi_deg=30, handle_up=False,
                   tip_mm=(-4.0, 0.0, 30.0)))
    # rod, probe B, with tissue walls
    for i, (phi, theta, wall) in enumerate([(0, 0, "beside"), (15, 10, "crossed"), (30, 0, "crossed"),
                                            (45, 15, None), (60, 0, "beside")]):
        sp, dr = nxt()
        s.append(Scene(f"rod_B_phi{phi:02d}" + (f"_{wall}" if wall else ""), "B", 200 + i, sp, dr,
                       instrument="rod", phi_deg=phi, theta_deg=theta, tip_mm=(-7.0, -1.0, 30.0 + phi / 4),
                       wall=wall, slab=(wall is None)))
    # anchor driver with markers, probe A and B, rolls all round, tips at several depths
    for i, (probe, phi, theta, roll, depth, slab, wall) in enumerate([
            ("A", 0, 0, 0, 32, False, None), ("A", 20, 0, 90, 38, True, None), ("A", 40, 10, 200, 44, False, None),
            ("A", 60, 0, 300, 36, True, None), ("A", 30, 20, 45, 40, False, "beside"),
            ("B", 10, 0, 135, 28, False, None), ("B", 30, 0, 250, 34, True, None), ("B", 50, 15, 20, 42, False, None),
            ("B", 20, 5, 330, 46, False, "crossed")]):
        sp, dr = nxt()
        s.append(Scene(f"anchor_{probe}_phi{phi:02d}_roll{roll:03d}" + (f"_{wall}" if wall else ""), probe,
                       300 + i, sp, dr, instrument="anchor", phi_deg=phi, theta_deg=theta, roll_deg=roll,
                       tip_mm=(-6.0, 0.5, depth), slab=slab, wall=wall, gain_db=(2.0 if i % 4 == 1 else 0.0)))
    # pyramidal (sector) volumes
    for i, (inst, probe, phi, theta, roll, slab) in enumerate([
            ("rod", "A", 10, 0, 0, True), ("rod", "B", 40, 10, 0, False),
            ("anchor", "A", 30, 0, 60, False), ("anchor", "B", 20, 10, 170, True)]):
        _, dr = nxt()
        sp = [(0.6, 0.7, 0.5), (0.8, 0.8, 0.6), (0.7, 0.6, 0.8), (0.6, 0.8, 0.5)][i]  # sector volumes are larger
        s.append(Scene(f"pyr_{inst}_{probe}_phi{phi:02d}", probe, 400 + i, sp, dr, fov="pyramid",
                       instrument=inst, phi_deg=phi, theta_deg=theta, roll_deg=roll, tip_mm=(-5.0, 0.0, 40.0),
                       slab=slab))
    # no instrument: water, slab, wall + slab, a bright leaflet-like sheet, a sector with tissue
    for i, (probe, slab, wall, leaflet, fov) in enumerate([
            ("A", False, None, False, "linear"), ("B", True, None, False, "linear"),
            ("A", True, "crossed", False, "linear"), ("B", True, None, True, "linear"),
            ("A", True, "beside", True, "pyramid")]):
        sp, dr = nxt()
        sp = (0.7, 0.7, 0.6) if fov == "pyramid" else sp
        s.append(Scene(f"empty_{probe}_{i}", probe, 500 + i, sp, dr, fov=fov, slab=slab, wall=wall, leaflet=leaflet,
                       noise_db=-50.0 if i == 0 else -60.0))
    # the X fiducial (two crossed strings), with and without an instrument
    for i, (probe, inst, slab, fov, rot) in enumerate([
            ("A", None, False, "linear", (20.0, 10.0)), ("B", None, True, "linear", (-35.0, 25.0)),
            ("A", "anchor", True, "linear", (10.0, 5.0)), ("B", "rod", False, "linear", (50.0, 15.0)),
            ("A", None, True, "pyramid", (0.0, 20.0))]):
        sp, dr = nxt()
        sp = (0.8, 0.7, 0.6) if fov == "pyramid" else sp
        s.append(Scene(f"xtarget_{probe}_{i}" + (f"_{inst}" if inst else ""), probe, 600 + i, sp, dr, fov=fov,
                       instrument=inst, phi_deg=15.0, roll_deg=30.0 * i, tip_mm=(-6.0, 4.0, 36.0),
                       slab=slab, target=True, target_mm=(3.0, -2.0, 42.0), target_rot_deg=rot))
    return s


# ---------------------------------------------------------------------------------------------
# Geometry of the scene (mm, us frame: x lateral, y elevation, z depth; the array at z = 0)
# ---------------------------------------------------------------------------------------------


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def shaft_direction(scene: Scene) -> np.ndarray:
    """Unit axis from the tip toward the handle (Eq. 3.10 with theta, phi; handle up or down)."""
    t, p = math.radians(scene.theta_deg), math.radians(scene.phi_deg)
    d = np.array([math.cos(t) * math.cos(p), math.sin(t) * math.cos(p), math.sin(p)])
    # the handle leaves the field on the +x side, above (toward the probe) or below the tip
    d[2] = -abs(d[2]) if scene.handle_up else abs(d[2])
    return d


def roll_frame(d):
    """(e1, e2): echoguide.geometry.roll_reference (e1: -z made perpendicular to d; e2 = d x e1)."""
    ref = np.array([0.0, 0.0, -1.0]) if math.hypot(d[0], d[1]) >= 1e-6 else np.array([1.0, 0.0, 0.0])
    e1 = _unit(ref - ref @ d * d)
    return e1, np.cross(d, e1)


def _cylinder_surface(rng, tip, d, radius, s0, s1, density_per_mm2):
    """Random points on the cylinder surface between axial offsets s0..s1 from the tip: (points, normals, s, azimuth)."""
    area = 2 * math.pi * radius * (s1 - s0)
    n = rng.poisson(density_per_mm2 * area)
    s = rng.uniform(s0, s1, n)
    az = rng.uniform(0, 2 * math.pi, n)
    e1, e2 = roll_frame(d)
    normal = np.cos(az)[:, None] * e1 + np.sin(az)[:, None] * e2
    pts = tip + s[:, None] * d + radius * normal
    return pts, normal, s, az


def _instrument_scatterers(scene, rng, src):
    """Scatterers of the instrument's echogenic surface, facing the source; (points, amplitudes, truth)."""
    d = shaft_direction(scene)
    tip = np.asarray(scene.tip_mm, float)
    diameter = 5.0 if scene.instrument == "rod" else 2.1
    radius = diameter / 2
    length = 120.0  # reaches well beyond the field on the handle side
    density = 12.0  # scatterers per mm^2 of surface (many per resolution cell: a rough coating)
    a_surface = 6.0  # ~ +25 dB above the tissue speckle of a resolution cell at probe A
    pts, nrm, s, az = _cylinder_surface(rng, tip, d, radius, 0.0, length, density)
    amp = a_surface * np.ones(len(pts))
    parts = [(pts, nrm, amp)]
    # tip: the flat end cap
    n_cap = rng.poisson(density * math.pi * radius ** 2)
    rr = radius * np.sqrt(rng.uniform(0, 1, n_cap))
    aa = rng.uniform(0, 2 * math.pi, n_cap)
    e1, e2 = roll_frame(d)
    cap = tip + rr[:, None] * (np.cos(aa)[:, None] * e1 + np.sin(aa)[:, None] * e2)
    parts.append((cap, np.repeat(-d[None], n_cap, axis=0), a_surface * np.ones(n_cap)))
    truth = {"kind": "coated_rod" if scene.instrument == "rod" else "anchor_driver", "diameter_mm": diameter,
             "tip_mm": tip.tolist(), "direction": d.tolist(), "roll_rad": None, "markers": None}
    if scene.instrument == "anchor":
        lay = ANCHOR_MARKERS
        h, bw = lay["height_mm"], lay["band_width_mm"]
        # polyurethane foam: closed air cells, an impedance mismatch thousands of times that of the solid
        # coating (thesis Table 3.1, air against water), a strong diffuse scatterer: ~ +16 dB above the
        # PTFE coating (the markers are distinct bright bands in the thesis' Figs. 3.3B and 3.4B)
        a_marker = 6.0 * a_surface
        for r_off in lay["ring_offsets_mm"]:
            p, n_, _, _ = _cylinder_surface(rng, tip, d, radius + h, r_off - bw / 2, r_off + bw / 2, 3 * density)
            parts.append((p, n_, a_marker * np.ones(len(p))))
        # helix: at azimuth alpha (instrument frame, x at roll) at offset start + pitch * alpha / 2pi
        roll = math.radians(scene.roll_deg)
        start, pitch = lay["helix_start_mm"], lay["helix_pitch_mm"]
        p, n_, s_h, az_h = _cylinder_surface(rng, tip, d, radius + h, start - bw, start + pitch + bw, 3 * density)
        alpha = (az_h - roll) % (2 * math.pi)  # azimuth in the instrument frame
        on_helix = np.abs(((s_h - start - pitch * alpha / (2 * math.pi)) + pitch / 2) % pitch - pitch / 2) < bw / 2
        on_helix &= (s_h - start) >= -bw / 2
        on_helix &= (s_h - start) <= pitch + bw / 2
        parts.append((p[on_helix], n_[on_helix], a_marker * np.ones(int(on_helix.sum()))))
        truth["roll_rad"] = roll
        truth["markers"] = dict(lay)
    pts = np.concatenate([p for p, _, _ in parts])
    nrm = np.concatenate([n for _, n, _ in parts])
    amp = np.concatenate([a for _, _, a in parts])
    # diffuse (Lambertian) coating seen from the source: only the facing surface, amplitude ~ sqrt(cos)
    to_src = src[None] - pts
    to_src /= np.linalg.norm(to_src, axis=1, keepdims=True)
    cosi = np.sum(nrm * to_src, axis=1)
    keep = cosi > 0
    amp = amp[keep] * np.sqrt(cosi[keep]) * rng.standard_normal(int(keep.sum()))
    return pts[keep], amp, truth, (tip, d, radius + (ANCHOR_MARKERS["height_mm"] if scene.instrument == "anchor" else 0.0))


def _tissue_box(rng, center, axes, half, density_per_mm3, amp_std=1.0):
    """Speckle scatterers in an oriented box: axes (3, 3) rows, half sizes (3,)."""
    vol = 8 * half[0] * half[1] * half[2]
    n = rng.poisson(density_per_mm3 * vol)
    loc = rng.uniform(-1, 1, (n, 3)) * np.asarray(half)
    pts = center + loc @ np.asarray(axes)
    # myocardium-like heterogeneity: a slowly varying echogenicity (fibre bundles), +-4 dB
    k = rng.normal(size=(3, 3)) * 0.25
    ph = rng.uniform(0, 2 * math.pi, 3)
    mod = 10 ** ((4.0 / 20) * np.mean(np.sin(loc @ k.T + ph), axis=1))
    return pts, amp_std * mod * rng.standard_normal(n)


def _tissue_scatterers(scene, rng):
    parts = []
    density = 1.5  # per mm^3: 5-10 per resolution cell (-6 dB) at both probes (fully developed speckle)
    if scene.slab:
        parts.append(_tissue_box(rng, np.array([0.0, 0.0, scene.slab_depth_mm + 4.0]), np.eye(3),
                                 (30.0, 20.0, 4.0), density))
    if scene.wall is not None:
        # a 6 mm myocardium-like wall, tilted 60 degrees from the x-y plane
        if scene.wall == "crossed":
            # pierced by the shaft 14 mm from the tip (or, without an instrument, at x = 14 mm)
            d = shaft_direction(scene) if scene.instrument else np.array([1.0, 0.0, 0.0])
            c = np.asarray(scene.tip_mm, float) + 14.0 * d
            n = _unit([math.cos(math.radians(35)), 0.0, -math.sin(math.radians(35))])
        else:
            # beside the shaft: parallel to it, its near face 3 mm from the rim, on the -y side
            d = shaft_direction(scene) if scene.instrument else np.array([1.0, 0.0, 0.0])
            n = _unit(np.cross(d, [0.0, 0.0, 1.0])) if abs(d[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
            r = 2.5 if scene.instrument == "rod" else 1.05
            c = np.asarray(scene.tip_mm, float) + 20.0 * d + (r + 3.0 + 3.0) * n
        a1 = _unit(np.cross(n, [0.0, 1.0, 0.0]) if abs(n[1]) < 0.9 else np.cross(n, [1.0, 0.0, 0.0]))
        a2 = np.cross(n, a1)
        parts.append(_tissue_box(rng, c, np.stack([a1, a2, n]), (25.0, 15.0, 3.0), density, amp_std=1.5))
    if scene.leaflet:
        # a thin (1.5 mm), bright, curved sheet: a valve leaflet
        n = 30000
        u = rng.uniform(-12, 12, n)
        v = rng.uniform(-8, 8, n)
        w = rng.uniform(-0.75, 0.75, n)
        pts = np.stack([u, v, 38.0 + 0.02 * u ** 2 + 0.3 * u + w], axis=1)
        parts.append((pts, 3.0 * rng.standard_normal(n)))
    return parts


def _target_scatterers(scene, rng):
    """The X: two perpendicular 14 mm strings (0.3 mm suture: a line of scatterers) crossing at target_mm."""
    rot, tilt = (math.radians(a) for a in scene.target_rot_deg)
    d1 = np.array([math.cos(rot), math.sin(rot), 0.0])
    d2 = np.array([-math.sin(rot), math.cos(rot), 0.0])
    # tilt the X's plane about d1
    c, s = math.cos(tilt), math.sin(tilt)
    d2 = c * d2 + s * np.cross(d1, d2)
    centre = np.asarray(scene.target_mm, float)
    parts = []
    for dd in (d1, d2):
        n = rng.poisson(25.0 * 14.0)  # 25 per mm along the string
        t = rng.uniform(-7.0, 7.0, n)
        jitter = rng.normal(scale=0.1, size=(n, 3))
        parts.append((centre + t[:, None] * dd + jitter, 5.0 * rng.standard_normal(n)))
    normal = np.cross(d1, d2)
    truth = {"position_mm": centre.tolist(), "normal": _unit(normal).tolist(), "directions": [d1.tolist(), d2.tolist()],
             "string_length_mm": 14.0}
    return parts, truth


def _shadowed(pts, src, shaft):
    """True where the straight path from the virtual source to a point crosses the shaft (a cylinder)."""
    tip, d, radius = shaft
    u = pts - src[None]
    w0 = src - tip
    w0p = w0 - (w0 @ d) * d  # components perpendicular to the axis
    up = u - (u @ d)[:, None] * d[None]
    # the perpendicular distance along the path src + s u is convex in s: its minimum on [0, 1]
    s = np.clip(-(up @ w0p) / np.maximum(np.sum(up * up, axis=1), 1e-12), 0.0, 1.0)
    dist = np.linalg.norm(w0p[None] + s[:, None] * up, axis=1)
    axial = (w0 @ d) + s * (u @ d)  # the axis coordinate there (the shaft runs from the tip, s >= 0)
    return (dist < radius) & (axial >= 0.0) & (s < 1.0)


# ---------------------------------------------------------------------------------------------
# Imaging: SIMUS3, noise, RF2IQ, DASMTX3, depth gain, log compression
# ---------------------------------------------------------------------------------------------


def _param(probe: Probe):
    import pymust

    p = pymust.utils.Param()
    p.fc = probe.fc_hz
    p.bandwidth = probe.bandwidth_pct
    p.c = C_M_S
    n = probe.n_side
    g = (np.arange(n) - (n - 1) / 2) * probe.pitch_mm * 1e-3
    xe, ye = np.meshgrid(g, g)
    p.elements = np.stack([xe.ravel(), ye.ravel()])
    p.width = 0.9 * probe.pitch_mm * 1e-3
    p.height = 0.9 * probe.pitch_mm * 1e-3
    p.fs = 4 * p.fc
    p.fnumber = np.array([probe.fnumber, probe.fnumber])
    p.attenuation = 0.3  # dB/cm/MHz: water tank with tissue samples (soft tissue ~0.5; water ~0)
    return p


def _virtual_source_mm(probe: Probe, half_angle_deg: float) -> np.ndarray:
    """Diverging wave: a virtual point source behind the array whose wave spans +-half_angle at the edges."""
    return np.array([0.0, 0.0, -0.5 * probe.aperture_mm / math.tan(math.radians(half_angle_deg))])


def _grid(scene: Scene):
    """Voxel centres (nz, ny, nx, 3) in mm, the us_from_ijk affine, and the inside-field mask."""
    sx, sy, sz = scene.spacing_mm
    z0, z1 = scene.z_range_mm
    if scene.fov == "pyramid":
        ax, ay = (math.radians(a) for a in scene.half_angles_deg)
        wx, wy = 2 * z1 * math.tan(ax), 2 * z1 * math.tan(ay)
    else:
        wx, wy = scene.extent_mm
    nx, ny, nz = int(round(wx / sx)), int(round(wy / sy)), int(round((z1 - z0) / sz))
    origin = np.array([-(nx - 1) * sx / 2, -(ny - 1) * sy / 2, z0])
    A = np.eye(4)
    A[:3, :3] = np.diag([sx, sy, sz])
    A[:3, 3] = origin
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    xyz = np.stack([origin[0] + i * sx, origin[1] + j * sy, origin[2] + k * sz], axis=-1)
    if scene.fov == "pyramid":
        inside = ((np.abs(xyz[..., 0]) <= xyz[..., 2] * math.tan(ax)) &
                  (np.abs(xyz[..., 1]) <= xyz[..., 2] * math.tan(ay)))
    else:
        inside = np.ones(xyz.shape[:3], bool)
    return xyz, A, inside


def simulate(scene: Scene, out_dir: str) -> dict:
    import pymust

    t0 = time.time()
    rng = np.random.default_rng(scene.seed)
    probe = PROBES[scene.probe]
    param = _param(probe)
    half_angle = max(scene.half_angles_deg) if scene.fov == "pyramid" else 30.0
    src = _virtual_source_mm(probe, half_angle)
    pts_list, amp_list = [], []
    truth = {"instrument": None, "target": None}
    shaft = None
    if scene.instrument:
        p, a, truth["instrument"], shaft = _instrument_scatterers(scene, rng, src)
        pts_list.append(p)
        amp_list.append(a)
    other = _tissue_scatterers(scene, rng)
    if scene.target:
        tparts, truth["target"] = _target_scatterers(scene, rng)
        other += tparts
    for p, a in other:
        if shaft is not None:
            a = np.where(_shadowed(p, src, shaft), a * 10 ** (-40 / 20), a)
            # nothing inside the shaft
            keep = np.linalg.norm(np.cross(p - shaft[0], shaft[1]), axis=1) > shaft[2]
            p, a = p[keep], a[keep]
        pts_list.append(p)
        amp_list.append(a)
    pts = np.concatenate(pts_list) if pts_list else np.zeros((0, 3))
    amp = np.concatenate(amp_list) if amp_list else np.zeros(0)
    # keep what the transmit insonifies and the receive can reach (inside the field, +- 3 mm)
    xyz, A, inside = _grid(scene)
    lo = xyz[inside].min(axis=0) - 3.0
    hi = xyz[inside].max(axis=0) + 3.0
    keep = np.all((pts >= lo) & (pts <= hi), axis=1)
    pts, amp = pts[keep], amp[keep]
    # delays of the diverging wave (s) from the virtual source
    el = param.elements * 1e3  # mm
    dist = np.sqrt((el[0] - src[0]) ** 2 + (el[1] - src[1]) ** 2 + src[2] ** 2)
    delays = ((dist - dist.min()) * 1e-3 / C_M_S).reshape(1, -1)
    param.TXdelay = delays
    opt = pymust.utils.Options()
    opt.WaitBar = False
    opt.dBThresh = -50  # spectral components below -50 dB of the pulse's peak are left out
    # elements are about one wavelength wide: far-field radiation of the whole element (no splitting)
    opt.ElementSplitting = np.array([1, 1])
    if len(pts):
        m = pts * 1e-3
        RF, _ = pymust.simus3(m[:, 0].reshape(1, -1), m[:, 1].reshape(1, -1), m[:, 2].reshape(1, -1),
                              amp.reshape(1, -1), delays, param, opt)
    else:
        # water only: the receive window of the deepest voxel, noise alone
        nt = int(math.ceil(2 * (scene.z_range_mm[1] + 10) * 1e-3 / C_M_S * param.fs))
        RF = np.zeros((nt, el.shape[1]))
    # electronic noise (white, every channel) relative to the strongest element signal of a
    # reference echo level
    ref = float(np.max(np.abs(RF))) if np.any(RF) else 1e-3
    RF = RF + rng.standard_normal(RF.shape) * ref * 10 ** (scene.noise_db / 20)
    IQ = pymust.rf2iq(RF, param.fs, param.fc)
    # static Hann receive apodization over the array (element weights; sidelobes ~ -30 dB instead of -13 dB)
    hann = np.hanning(probe.n_side + 2)[1:-1]
    IQ = IQ * np.outer(hann, hann).ravel()[None]
    env = np.zeros(inside.shape, np.float64)
    pts_in = xyz[inside] * 1e-3
    vals = np.zeros(len(pts_in), np.complex128)
    chunk = 25000
    for c0 in range(0, len(pts_in), chunk):
        q = pts_in[c0:c0 + chunk]
        M = pymust.dasmtx3(1j * np.array(IQ.shape), q[:, 0], q[:, 1], q[:, 2], delays, param)
        vals[c0:c0 + chunk] = M @ IQ.ravel(order="F")
    env[inside] = np.abs(vals)
    # depth-gain compensation (the scanner's TGC): spherical spreading from the virtual source and
    # the round-trip attenuation of the medium at the centre frequency
    r_mm = np.linalg.norm(xyz - src, axis=-1)
    gain = r_mm * 10 ** (param.attenuation * (param.fc / 1e6) * 2 * (r_mm / 10) / 20)
    env *= gain
    # log compression over the dynamic range; 0 dB at the brightest echo, lifted by gain_db
    top = float(np.max(env)) if np.any(env > 0) else 1.0
    db = 20 * np.log10(np.maximum(env, 1e-30) / top) + scene.gain_db
    grey = np.clip(1.0 + db / scene.dynamic_range_db, 0.0, 1.0) * 255.0
    grey[~inside] = 0.0
    vox = np.round(grey).astype(np.uint8)
    meta = _write(scene, out_dir, vox, A, truth, probe, src, n_scat=len(pts), seconds=time.time() - t0)
    return meta


def _write(scene, out_dir, vox, A, truth, probe, src, n_scat, seconds):
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "src"))
    from echoguide.io import write_json_atomic, write_volume
    from echoguide.volume import Volume

    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, scene.name + ".nrrd")
    write_volume(path, Volume(vox, A), compression="gzip")
    sidecar = {
        "format": "echoguide-labels/1",
        "volume": os.path.basename(path),
        "instrument": truth["instrument"],
        "target": truth["target"],
        "field_of_view": field_of_view(scene, src),
        "imaging": {"simulator": "pymust SIMUS3 + DASMTX3 (validation/physics/generate.py)",
                    "probe": asdict(probe), "transmit": "one diverging wave", "receive_apodization": "Hann",
                    "virtual_source_mm": [float(v) for v in src],
                    "dynamic_range_db": scene.dynamic_range_db, "gain_db": scene.gain_db,
                    "spacing_mm": list(scene.spacing_mm), "noise_db": scene.noise_db,
                    "attenuation_db_cm_mhz": 0.3, "scatterers": int(n_scat), "seed": scene.seed},
        "scene": {k: v for k, v in asdict(scene).items() if k not in ("name", "probe", "seed")},
    }
    write_json_atomic(os.path.join(out_dir, scene.name + ".json"), sidecar)
    print(f"{scene.name}: {vox.shape[::-1]} voxels, {n_scat} scatterers, {seconds:.0f} s", flush=True)
    return sidecar


def field_of_view(scene: Scene, src) -> dict:
    """The sidecar's field of view (echoguide.volume.FieldOfView.to_dict): beams diverge from the virtual
    source over the whole box; a pyramidal volume images only the pyramid from the array's centre."""
    if scene.fov == "pyramid":
        return {"kind": "sector", "apex_mm": [0.0, 0.0, 0.0],
                "half_angles_deg": [float(a) for a in scene.half_angles_deg]}
    return {"kind": "sector", "apex_mm": [float(v) for v in src], "half_angles_deg": None}


def relabel(scenes, out_dir):
    """Rewrite the field of view of existing sidecars (the schema changed after they were simulated)."""
    import json as _json

    for scene in scenes:
        path = os.path.join(out_dir, scene.name + ".json")
        if not os.path.exists(path):
            continue
        with open(path) as fh:
            side = _json.load(fh)
        probe = PROBES[scene.probe]
        src = _virtual_source_mm(probe, max(scene.half_angles_deg) if scene.fov == "pyramid" else 30.0)
        side["field_of_view"] = field_of_view(scene, src)
        side["imaging"]["virtual_source_mm"] = [float(v) for v in src]
        with open(path, "w") as fh:
            _json.dump(side, fh, indent=2)


def _run(args):
    scene, out = args
    simulate(scene, out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "volumes"))
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--only", nargs="*", help="scene names to (re)generate")
    ap.add_argument("--list", action="store_true", help="list the scenes and exit")
    ap.add_argument("--relabel", action="store_true", help="only rewrite the sidecars' field of view")
    a = ap.parse_args(argv)
    scenes = _scenes()
    if a.list:
        for s in scenes:
            print(s.name)
        return 0
    if a.only:
        unknown = set(a.only) - {s.name for s in scenes}
        if unknown:
            ap.error(f"unknown scenes: {sorted(unknown)}")
        scenes = [s for s in scenes if s.name in a.only]
    if a.relabel:
        relabel(scenes, a.out)
        return 0
    # smallest first (a quick first look); the result does not depend on the order
    scenes.sort(key=lambda sc: int(_grid(sc)[2].sum()))
    work = [(s, a.out) for s in scenes]
    if a.jobs > 1:
        pool = multiprocessing.get_context("spawn").Pool(a.jobs)
        try:
            for _ in pool.imap_unordered(_run, work):
                pass
            pool.close()
        finally:
            pool.terminate()  # no orphaned workers on an interrupt or an error
            pool.join()
    else:
        for w in work:
            _run(w)
    return 0


if __name__ == "__main__":
    sys.exit(main())
