"""PNG previews of volumes: orthogonal slices and maximum-intensity projections.

The montage shows, for one volume, the three central slices (x-z, y-z, x-y
through a chosen point) in the top row and the maximum-intensity projections
along y, x and z in the bottom row, each resampled to isotropic pixels so
millimetres look the same in every panel. Depth (z) runs downward, as on a
scanner. Optional points (e.g. ground-truth instrument tip, target) are
drawn as small coloured crosses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from echoguide.volume import Volume

__all__ = ["montage", "save_montage", "save_montage_grid"]

_COLOURS = [(255, 60, 60), (60, 220, 60), (80, 160, 255), (255, 200, 0), (255, 0, 255)]


def _resample(img: np.ndarray, spacing_rc: tuple[float, float], px_mm: float) -> np.ndarray:
    """Nearest-neighbour resample of a 2-D image (rows, cols) to square pixels of ``px_mm``."""
    rows = max(1, int(round(img.shape[0] * spacing_rc[0] / px_mm)))
    cols = max(1, int(round(img.shape[1] * spacing_rc[1] / px_mm)))
    r = np.minimum((np.arange(rows) * px_mm / spacing_rc[0]).astype(int), img.shape[0] - 1)
    c = np.minimum((np.arange(cols) * px_mm / spacing_rc[1]).astype(int), img.shape[1] - 1)
    return img[np.ix_(r, c)]


def montage(volume: Volume, *, point_mm=None, marks_mm=None, px_mm: float | None = None,
            title: str | None = None) -> Image.Image:
    """Build the slice + MIP montage of ``volume`` as a PIL RGB image.

    Parameters
    ----------
    volume : Volume
        Axis-aligned volume (the simulator's; oblique affines use index axes).
    point_mm : (3,) array, optional
        Slice position in the us frame (default: the volume centre).
    marks_mm : sequence of (3,) arrays, optional
        Points drawn as crosses on every panel (projected).
    px_mm : float, optional
        Pixel size of the montage (default: the smallest voxel spacing).
    title : str, optional
        Text drawn in the top-left corner.
    """
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a Volume, got {type(volume).__name__}")
    vox = volume.voxels
    if vox.dtype != np.uint8:
        lo, hi = np.percentile(vox, [0.5, 99.5])
        vox = np.clip((vox - lo) / max(hi - lo, 1e-12) * 255, 0, 255).astype(np.uint8)
    sx, sy, sz = volume.spacing_mm
    px = float(px_mm) if px_mm is not None else float(min(sx, sy, sz))
    nz, ny, nx = vox.shape
    c = volume.center_mm if point_mm is None else np.asarray(point_mm, dtype=float)
    i, j, k = np.clip(np.rint(volume.ijk_from_us_points(c)).astype(int), 0, [nx - 1, ny - 1, nz - 1])
    panels = [  # (image rows x cols, (row spacing, col spacing), axes for marks: (row axis, col axis))
        (vox[:, j, :], (sz, sx), (2, 0), "x-z slice"),
        (vox[:, :, i], (sz, sy), (2, 1), "y-z slice"),
        (vox[k, :, :], (sy, sx), (1, 0), "x-y slice"),
        (vox.max(axis=1), (sz, sx), (2, 0), "MIP along y"),
        (vox.max(axis=2), (sz, sy), (2, 1), "MIP along x"),
        (vox.max(axis=0), (sy, sx), (1, 0), "MIP along z"),
    ]
    images = [_resample(p[0], p[1], px) for p in panels]
    gap = 6
    col_w = [max(images[a].shape[1], images[a + 3].shape[1]) for a in range(3)]
    row_h = [max(im.shape[0] for im in images[:3]), max(im.shape[0] for im in images[3:])]
    W = sum(col_w) + gap * 4
    H = sum(row_h) + gap * 3 + 14
    canvas = Image.new("RGB", (W, H), (24, 24, 24))
    draw = ImageDraw.Draw(canvas)
    ijk_marks = [volume.ijk_from_us_points(np.asarray(m, dtype=float)) for m in (marks_mm or [])]
    spacing_xyz = (sx, sy, sz)
    for n, (im, (_, sp, axes, label)) in enumerate(zip(images, panels)):
        r, col = divmod(n, 3)
        x0 = gap + sum(col_w[:col]) + gap * col
        y0 = 14 + gap + (row_h[0] + gap) * r
        canvas.paste(Image.fromarray(im).convert("RGB"), (x0, y0))
        draw.text((x0 + 2, y0 + 2), label, fill=(200, 200, 200))
        for m_i, ijk in enumerate(ijk_marks):
            rr = ijk[axes[0]] * spacing_xyz[axes[0]] / px
            cc = ijk[axes[1]] * spacing_xyz[axes[1]] / px
            colour = _COLOURS[m_i % len(_COLOURS)]
            draw.line([(x0 + cc - 4, y0 + rr), (x0 + cc + 4, y0 + rr)], fill=colour)
            draw.line([(x0 + cc, y0 + rr - 4), (x0 + cc, y0 + rr + 4)], fill=colour)
    if title:
        draw.text((gap, 2), title, fill=(255, 255, 255))
    return canvas


def save_montage(path, volume: Volume, **kw) -> Path:
    """Write :func:`montage` as a PNG; returns the path."""
    path = Path(path)
    montage(volume, **kw).save(path, format="PNG")
    return path


def save_montage_grid(path, images: list[Image.Image], *, columns: int = 1) -> Path:
    """Stack several montages into one PNG (``columns`` per row)."""
    if not images:
        raise ValueError("images must not be empty")
    w = max(im.width for im in images)
    h = max(im.height for im in images)
    rows = -(-len(images) // columns)
    canvas = Image.new("RGB", (w * columns, h * rows), (0, 0, 0))
    for n, im in enumerate(images):
        r, c = divmod(n, columns)
        canvas.paste(im, (c * w, r * h))
    path = Path(path)
    canvas.save(path, format="PNG")
    return path
