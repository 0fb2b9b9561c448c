"""Sample sets of the vector kinds, drawn stratified per frame.

The optimiser only permutes values within a frame, so what is drawn here is exactly
the distribution of the mask. Each frame gets a well-spread point set in the
distribution's parameter space [0, 1)^k (jittered strata for k = 1, a randomly
shifted Kronecker lattice R_k for k >= 2), mapped by an area-preserving map or by
inverting the env map's CDF. All randomness is stbn.rng, so draws are the same on
every platform.

Directions use z up: theta from +z, phi from +x towards +y. Env maps are lat-long:
row 0 is theta = 0 (+z), column 0 is phi = 0, u = phi / 2 pi.
"""
import functools
import hashlib
import os
from dataclasses import dataclass

import numpy as np

from stbn.rng import STREAMS, random_bits, uniform
from stbn.fields import SpecError

LUMINANCE = (0.3, 0.59, 0.11)


@dataclass(frozen=True)
class Draw:
    values: np.ndarray      # (D, n, C) float64, n = H * W samples per frame
    pdf: np.ndarray         # (D, n) density of each sample (solid angle for directions)
    pdf_max: float          # the distribution's largest density (alpha = pdf / pdf_max)


def _kronecker_alphas(k):
    """R_k sequence steps 1 / g^j, with g the root > 1 of x^(k+1) = x + 1."""
    g = 2.0
    for _ in range(64):
        g = (1.0 + g) ** (1.0 / (k + 1))
    return np.array([1.0 / g ** (j + 1) for j in range(k)])


def stratified(seed, frame, n, k):
    """(n, k) well-spread points in [0, 1)^k for one frame."""
    u = uniform(seed, STREAMS["frame_shift"] + frame, n + k)
    if k == 1:
        return ((np.arange(n) + u[:n]) / n)[:, None]
    i = np.arange(n, dtype=np.float64)[:, None]
    return np.mod(u[n:n + k][None, :] + i * _kronecker_alphas(k)[None, :], 1.0)


def start_order(seed, frame, n):
    """A random permutation of range(n): which sample each pixel starts with."""
    return np.argsort(random_bits(seed, STREAMS["start_order"] + frame, n))


def _sphere(t_z, t_phi, z_lo):
    """Area-preserving map to the sphere cap z in [z_lo, 1]."""
    z = 1.0 - (1.0 - z_lo) * t_z
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = 2.0 * np.pi * t_phi
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def draw(spec):
    """The samples of every frame for a normalised spec of a vector kind."""
    w, h, d = spec["size"]
    n = w * h
    kind = spec["kind"]
    env = load_envmap(spec["image"]) if kind == "envmap" else None
    values, pdfs = [], []
    for z in range(d):
        if kind == "vector":
            t = stratified(spec["seed"], z, n, spec["dim"])
            v = 2.0 * t - 1.0 if spec["range"] == "signed" else t
            pdf = np.full(n, 0.5 ** spec["dim"] if spec["range"] == "signed" else 1.0)
        elif kind == "unitvec" and spec["dim"] == 1:
            v = np.where(stratified(spec["seed"], z, n, 1) < 0.5, -1.0, 1.0)
            pdf = np.full(n, 0.5)
        elif kind == "unitvec" and spec["dim"] == 2:
            phi = 2.0 * np.pi * stratified(spec["seed"], z, n, 1)[:, 0]
            v = np.stack([np.cos(phi), np.sin(phi)], axis=-1)
            pdf = np.full(n, 1.0 / (2.0 * np.pi))
        else:
            t = stratified(spec["seed"], z, n, 2)
            if kind == "unitvec":
                v, pdf = _sphere(t[:, 0], t[:, 1], -1.0), np.full(n, 1.0 / (4.0 * np.pi))
            elif kind == "hemisphere":
                v, pdf = _sphere(t[:, 0], t[:, 1], 0.0), np.full(n, 1.0 / (2.0 * np.pi))
            elif kind == "cosine":
                # Disc area r^2 = t uniform, lifted to the hemisphere: pdf = z / pi.
                r = np.sqrt(t[:, 0])
                phi = 2.0 * np.pi * t[:, 1]
                zc = np.sqrt(np.maximum(0.0, 1.0 - t[:, 0]))
                v = np.stack([r * np.cos(phi), r * np.sin(phi), zc], axis=-1)
                pdf = zc / np.pi
            else:
                v, pdf = env.sample(t)
        if v.shape[-1] > 1 and kind != "vector":
            v = _unit(v)
        values.append(v)
        pdfs.append(pdf)
    # Constant densities are their own maximum; cosine peaks at z = 1.
    pdf_max = env.pdf_max if env else 1.0 / np.pi if kind == "cosine" else float(pdfs[0][0])
    return Draw(np.stack(values), np.stack(pdfs), float(pdf_max))


class EnvMap:
    """Piecewise-constant importance sampling of a lat-long luminance image.

    A pixel is chosen with probability L * (its solid angle), then a direction is
    drawn uniformly in solid angle inside it, so the density is exactly
    L / sum(L * solid angle) per steradian.
    """

    def __init__(self, luminance):
        self.lum = luminance                       # (Hm, Wm), checked: finite, >= 0
        hm, wm = luminance.shape
        self.cos_edges = np.cos(np.pi * np.arange(hm + 1) / hm)   # row top/bottom
        band = self.cos_edges[:-1] - self.cos_edges[1:]
        weight = luminance * (2.0 * np.pi / wm) * band[:, None]
        self.total = weight.sum()
        self.rows = _cdf(weight.sum(axis=1))
        self.cols = [_cdf(r) for r in weight]
        self.pdf_max = float(luminance.max() / self.total)

    def sample(self, t):
        """Directions (n, 3) and their densities for points t in [0, 1)^2."""
        wm = self.lum.shape[1]
        row, f_row = _invert(self.rows, t[:, 0])
        col = np.empty_like(row)
        f_col = np.empty_like(t[:, 1])
        for i in np.unique(row):
            sel = row == i
            col[sel], f_col[sel] = _invert(self.cols[i], t[sel, 1])
        z = self.cos_edges[row] - f_row * (self.cos_edges[row] - self.cos_edges[row + 1])
        r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
        phi = 2.0 * np.pi * (col + f_col) / wm
        dirs = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)
        return dirs, self.lum[row, col] / self.total

    def direction_cell(self, dirs):
        """(row, col) of the env map pixel that each direction falls in."""
        hm, wm = self.lum.shape
        theta = np.arccos(np.clip(dirs[:, 2], -1.0, 1.0))
        phi = np.mod(np.arctan2(dirs[:, 1], dirs[:, 0]), 2.0 * np.pi)
        row = np.minimum((theta / np.pi * hm).astype(int), hm - 1)
        col = np.minimum((phi / (2.0 * np.pi) * wm).astype(int), wm - 1)
        return row, col


def _cdf(weights):
    c = np.concatenate([[0.0], np.cumsum(weights)])
    return c / c[-1] if c[-1] > 0 else c


def _invert(cdf, t):
    """Bin of each t (zero-width bins are never chosen) and the position inside it."""
    i = np.clip(np.searchsorted(cdf, t, side="right") - 1, 0, len(cdf) - 2)
    width = cdf[i + 1] - cdf[i]
    f = np.where(width > 0, (t - cdf[i]) / np.where(width > 0, width, 1.0), 0.5)
    return i, np.clip(f, 0.0, 1.0 - 1e-12)


def check_image(value):
    """The `image` field: a readable lat-long image path (read and checked here)."""
    if value in (None, ""):
        raise SpecError("image", "required: a lat-long EXR or HDR environment map")
    if not isinstance(value, str):
        raise SpecError("image", f"must be a file path, got {value!r}")
    load_envmap(value)
    return value


def load_envmap(path):
    st = os.stat(path) if os.path.isfile(path) else None
    if st is None:
        raise SpecError("image", f"{path} does not exist or is not a file")
    # Keyed by what any write changes (ctime, inode), not only size and mtime, which
    # `cp -p` keeps: a replaced image is never decoded from its old pixels.
    return _load_envmap(os.path.abspath(path), (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns,
                                                st.st_ctime_ns))


@functools.lru_cache(maxsize=4)
def _load_envmap(path, signature):
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(path)
    if inp is None:
        err = oiio.geterror().strip()
        raise SpecError("image", f"cannot read {path}: {err.splitlines()[0] if err else 'unknown format'}")
    try:
        spec = inp.spec()
        pixels = inp.read_image("float")
    finally:
        inp.close()
    if pixels is None:
        raise SpecError("image", f"cannot read pixels of {path}")
    pixels = np.asarray(pixels, dtype=np.float64).reshape(spec.height, spec.width, spec.nchannels)
    if not np.isfinite(pixels).all():
        raise SpecError("image", f"{path} contains NaN or infinite pixels")
    lum = pixels[..., :3] @ np.array(LUMINANCE) if spec.nchannels >= 3 else pixels[..., 0]
    if (lum < 0).any():
        raise SpecError("image", f"{path} has negative luminance (min {lum.min():g}); must be >= 0")
    if not (lum > 0).any():
        raise SpecError("image", f"{path} has zero luminance everywhere; must be > 0 somewhere")
    return EnvMap(lum)


def image_digest(path):
    """sha256 of the env map file: part of the canonical spec, so of the mask's key."""
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def white(spec):
    """The random start: values (D, H, W, C), the stratified draw in its random start
    order; the Draw itself; and the order (D, H*W), the sample each pixel starts with."""
    w, h, d = spec["size"]
    samples = draw(spec)
    order = np.stack([start_order(spec["seed"], z, w * h) for z in range(d)])
    values = np.take_along_axis(samples.values, order[..., None], axis=1)
    return values.reshape(d, h, w, -1), samples, order
