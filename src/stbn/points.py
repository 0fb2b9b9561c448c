"""Thresholded point sets of a scalar mask (`stbn points`): per frame, the pixels whose
value is below the density P, with figures that say how blue they are.

Uses: stochastic transparency, instancing, light sampling: a frame's points are a
blue-noise sample set of density P, and each pixel is on in about every 1/P-th frame.
Frames are the mask's frames in file order; a 4-D mask's (z, w) frames are grouped by w
and the temporal figures run along z within each group.
"""
import json
import pathlib

import numpy as np

from stbn import masks
from stbn.analysis import ANALYSIS_SEED, lf_xy
from stbn.rng import STREAMS, random_subset

FORMATS = ("csv", "npy", "json")


def threshold(mask, density):
    """On-pixels (F, H, W) bool of frames (F, H, W): value < density."""
    return np.asarray(mask, dtype=np.float64) < density


def point_lists(on):
    """(N, 3) int64 rows (frame, x, y), by frame, then y, then x."""
    f, y, x = np.nonzero(on)
    return np.stack([f, x, y], axis=1).astype(np.int64)


PAIRWISE = 1 << 22        # frames with at most this many point pairs: direct distances


def _torus_d2(a, b, h, w):
    dy = np.abs(a[:, None, 0] - b[None, :, 0])
    dx = np.abs(a[:, None, 1] - b[None, :, 1])
    return np.minimum(dy, h - dy) ** 2 + np.minimum(dx, w - dx) ** 2


def _frame_nearest(frame):
    """Nearest-neighbour distances (toroidal) of a frame's points, in nonzero order;
    inf for a lone point. Sparse frames: all pairs. Dense ones: offsets in order of
    distance (rings of doubling radius): a roll finds the points whose nearest
    neighbour is exactly that far."""
    h, w = frame.shape
    pts = np.argwhere(frame)
    if len(pts) * len(pts) <= PAIRWISE:
        d2 = _torus_d2(pts, pts, h, w).astype(np.float64)
        np.fill_diagonal(d2, np.inf)
        return np.sqrt(d2.min(axis=1)) if len(pts) else np.array([])
    nn = np.full(frame.shape, np.inf)
    seen, lo, r = {(0, 0)}, -1, 2
    while np.isinf(nn[frame]).any() and lo < (h // 2) ** 2 + (w // 2) ** 2:
        ring = sorted((dy * dy + dx * dx, dy, dx) for dy in range(-min(r, h // 2), min(r, h // 2) + 1)
                      for dx in range(-min(r, w // 2), min(r, w // 2) + 1)
                      if lo < dy * dy + dx * dx <= r * r)
        for d2, dy, dx in ring:
            if (dy % h, dx % w) in seen:          # the same pixel again (short axes)
                continue
            seen.add((dy % h, dx % w))
            hit = frame & np.isinf(nn) & np.roll(frame, (dy, dx), axis=(0, 1))
            nn[hit] = np.sqrt(d2)
        lo, r = r * r, 2 * r
    return nn[frame]


def _nn_figures(on):
    per_frame = [v[np.isfinite(v)] for v in map(_frame_nearest, on)]
    means = [float(v.mean()) for v in per_frame if len(v)]
    mins = [float(v.min()) for v in per_frame if len(v)]
    return {"nn_mean": float(np.mean(means)) if means else None,
            "nn_min": float(np.min(mins)) if mins else None}


def white_like(on, seed=ANALYSIS_SEED):
    """White point sets with each frame's count (seeded, the same on every run)."""
    f, h, w = on.shape
    out = np.zeros_like(on)
    for z, count in enumerate(on.reshape(f, -1).sum(axis=1)):
        out[z].reshape(-1)[random_subset(seed, STREAMS["white_points"] + z, h * w, int(count))] = True
    return out


def temporal_gaps(on, depth):
    """Cyclic gaps (frames) between a pixel's successive on-frames along z, over all
    pixels of frames grouped `depth` at a time (the mask repeats every depth frames)."""
    f, h, w = on.shape
    seq = on.reshape(f // depth, depth, h * w).transpose(0, 2, 1).reshape(-1, depth)
    gaps = []
    for row in seq:
        z = np.flatnonzero(row)
        if len(z):
            gaps.append(np.diff(np.append(z, z[0] + depth)))
    return np.concatenate(gaps) if gaps else np.array([])


def quality(on, density, depth):
    """Figures of point sets (F, H, W) beside white sets of the same counts."""
    white = white_like(on)
    out = {"density": density, "frames": int(on.shape[0]), "points": int(on.sum())}
    for name, sets in (("mask", on), ("white", white)):
        gaps = temporal_gaps(sets, depth)
        never = 1.0 - float(sets.reshape(-1, depth, *sets.shape[1:]).any(axis=1).mean())
        out[name] = {
            **_nn_figures(sets),
            # radially averaged spectrum of the binary frames: share below 0.125 cycles/px
            "lf_xy": float(lf_xy(sets.astype(np.float64))) if sets.any() else None,
            "gap_mean": float(gaps.mean()) if len(gaps) else None,
            "gap_std": float(gaps.std()) if len(gaps) else None,
            "pixels_never_on": never,
        }
    out["gap_expected"] = 1.0 / density
    return out


def write_atomic(path, fmt, on, record):
    """Write the point lists (and, for json, the figures) to path atomically."""
    path = pathlib.Path(path).absolute()
    rows = point_lists(on)
    with masks.atomic_path(path) as tmp, open(tmp, "wb") as f:
        if fmt == "npy":
            np.save(f, rows)
        elif fmt == "csv":
            f.write(b"frame,x,y\n")
            np.savetxt(f, rows, fmt="%d", delimiter=",")
        else:
            frames = [[] for _ in range(on.shape[0])]
            for z, x, y in rows.tolist():
                frames[z].append([x, y])
            f.write((json.dumps({**record, "frames": frames}) + "\n").encode())
