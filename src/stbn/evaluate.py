"""Rendered error of masks, the talk's scene-level comparisons: dithering and AO.

Both go through one pipeline, the renderer's denoiser: per frame, a 1-sample-per-pixel
estimate from the mask, a Gaussian blur (wrapped), then an EMA over frames (TAA); the
error is the RMSE per frame against the blurred converged image.

The camera is still, or moving: the scene then slides under the screen by MOTION
pixels per frame while the mask stays fixed on the screen, and the history is
reprojected exactly (an integer shift on a periodic scene). Reprojection is done in
scene space, which is the same thing: there the history stays put and the mask
slides by -MOTION per frame, so a scene point no longer sees one pixel's temporal
sequence of mask values but a diagonal path through the volume - the "smudging"
engines report for blue noise under TAA.
"""
import numpy as np

from stbn.rng import STREAMS, uniform

MOTION = (1, 2)            # moving camera: (x, y) pixels per frame
BLUR_SIGMA = 1.3435        # FAST's spatial filter (self-convolved: STBN's sigma 1.9)
ALPHA = 0.1                # TAA's EMA weight of the new frame
IMAGES = ("astronaut", "chelsea", "coffee")   # photographs in scikit-image's wheel


class EvaluateError(ValueError):
    """Bad input; str() is the one line to show."""


def gaussian_blur(img, sigma):
    """Wrapped Gaussian blur over the first two axes (H, W[, C]), via the FFT."""
    if sigma <= 0:
        return img
    h, w = img.shape[:2]
    fy, fx = np.fft.fftfreq(h)[:, None], np.fft.fftfreq(w)[None, :]
    gain = np.exp(-2 * (np.pi * sigma) ** 2 * (fx ** 2 + fy ** 2))
    if img.ndim == 3:
        gain = gain[..., None]
    return np.real(np.fft.ifft2(np.fft.fft2(img, axes=(0, 1)) * gain, axes=(0, 1)))


def mask_in_scene(mask, shape, t, moving):
    """Mask frame t (mod D) tiled over a scene of `shape` (H, W), as seen at scene
    points: with a moving camera, scene point q sits under screen pixel q + t*MOTION."""
    d, mh, mw = mask.shape[:3]
    h, w = shape
    dx, dy = (t * MOTION[0], t * MOTION[1]) if moving else (0, 0)
    ys = (np.arange(h) + dy) % mh
    xs = (np.arange(w) + dx) % mw
    return mask[t % d][np.ix_(ys, xs)]


def error_curve(estimate, reference, mask, frames, moving, sigma=BLUR_SIGMA, alpha=ALPHA, images=None):
    """RMSE per frame of the blurred EMA of estimate(mask_frame) against the blurred
    reference; mask_frame is mask_in_scene of frame t. images (a dict) receives what is
    compared: "first" (frame 1's estimate, unfiltered), "last" (the filtered history
    after the last frame) and "target" (the blurred reference)."""
    target = gaussian_blur(reference, sigma)
    history, errors = None, []
    for t in range(frames):
        raw = estimate(mask_in_scene(mask, reference.shape[:2], t, moving))
        sample = gaussian_blur(raw, sigma)
        history = sample if history is None else alpha * sample + (1 - alpha) * history
        errors.append(float(np.sqrt(np.mean((history - target) ** 2))))
        if images is not None and t == 0:
            images["first"] = raw
    if images is not None:
        images.update(last=history, target=target)
    return np.array(errors)


# Dithering ------------------------------------------------------------------------

def load_photo(name_or_path, mask_size, downsample=2):
    """A photograph as float (H, W, 3) in [0, 1], cropped to a multiple of the mask's
    frame size: a file, or one of IMAGES from scikit-image's wheel (no download)."""
    import pathlib

    from stbn.masks import _read_image
    if name_or_path in IMAGES:
        try:
            from importlib.resources import files
            path = files("skimage") / "data" / f"{name_or_path}.png"
        except ModuleNotFoundError:
            raise EvaluateError("image: the test photographs need scikit-image: "
                                "pip install 'stbn[evaluate]' (or give an IMAGE file)") from None
        if not path.is_file():
            raise EvaluateError(f"image: {name_or_path}.png is not in this scikit-image")
    else:
        path = pathlib.Path(name_or_path)
        if not path.is_file():
            raise EvaluateError(f"image: {path} is not a file (or one of {', '.join(IMAGES)})")
    try:
        img = _read_image(path)[0]
    except OSError as e:
        raise EvaluateError(f"image: {e}") from None
    img = img[..., :3] if img.shape[-1] >= 3 else np.repeat(img[..., :1], 3, axis=-1)
    if downsample > 1:
        h, w = (s // downsample * downsample for s in img.shape[:2])
        img = img[:h, :w].reshape(h // downsample, downsample, w // downsample, downsample, 3).mean(axis=(1, 3))
    mw, mh = mask_size[:2]
    h, w = img.shape[0] // mh * mh, img.shape[1] // mw * mw
    if h == 0 or w == 0:
        raise EvaluateError(f"image: {img.shape[1]}x{img.shape[0]} px is smaller than the mask's "
                            f"{mw}x{mh} frame")
    return np.clip(img[:h, :w], 0.0, 1.0)


def dither_curve(photo, mask, frames, moving, sigma=BLUR_SIGMA, alpha=ALPHA, images=None):
    """1 bit per channel: a pixel's channel is on where it exceeds the mask value
    (one scalar mask for all three channels); unbiased for a uniform mask."""
    return error_curve(lambda m: (photo > m[..., None]).astype(np.float64), photo, mask,
                       frames, moving, sigma, alpha, images)


# Ambient occlusion ----------------------------------------------------------------

AO_SIZE = 64              # the scene: a periodic height field of AO_SIZE^2 pixels
AO_RADIUS = 12.0          # occlusion distance (px)
AO_STEPS = 12             # ray-march steps
AO_STRATA = 32            # reference: AO_STRATA^2 stratified cosine directions per pixel


def scene_shape(mask_size, least=AO_SIZE):
    """(H, W): the smallest multiples of the mask's frame size of at least `least`."""
    return tuple(-(-least // s) * s for s in (mask_size[1], mask_size[0]))


def height_field(shape=(AO_SIZE, AO_SIZE)):
    """A periodic height field (px): a few round bumps and ridges on a torus, so a shift
    of the scene is exact."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w] + 0.5
    x, y = x / w * AO_SIZE, y / h * AO_SIZE      # bumps keep their size in px
    n = AO_SIZE
    hf = np.zeros(shape)
    bumps = [(0.25, 0.3, 0.09, 24.0), (0.7, 0.65, 0.12, 30.0), (0.55, 0.2, 0.06, 16.0),
             (0.15, 0.8, 0.08, 20.0), (0.85, 0.1, 0.05, 12.0)]
    for cx, cy, r, height in bumps:
        dx = (x / n - cx + 0.5) % 1 - 0.5
        dy = (y / n - cy + 0.5) % 1 - 0.5
        hf += height * np.exp(-(dx ** 2 + dy ** 2) / (2 * r ** 2))
    hf += 5.0 * np.sin(2 * np.pi * 4 * x / n) * np.cos(2 * np.pi * 3 * y / n)
    return hf


def _bilinear(hf, x, y):
    n, m = hf.shape
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(np.int64) % m, y0.astype(np.int64) % n
    x1, y1 = (x0 + 1) % m, (y0 + 1) % n
    return ((hf[y0, x0] * (1 - fx) + hf[y0, x1] * fx) * (1 - fy)
            + (hf[y1, x0] * (1 - fx) + hf[y1, x1] * fx) * fy)


def surface(hf):
    """Points (H, W, 3) at pixel centres and an orthonormal frame (t, b, n) per pixel."""
    y, x = np.mgrid[0:hf.shape[0], 0:hf.shape[1]] + 0.5
    gx = (np.roll(hf, -1, 1) - np.roll(hf, 1, 1)) / 2
    gy = (np.roll(hf, -1, 0) - np.roll(hf, 1, 0)) / 2
    normal = np.stack([-gx, -gy, np.ones_like(hf)], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    tangent = np.cross(normal, [0.0, 1.0, 0.0])
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
    bitangent = np.cross(normal, tangent)
    points = np.stack([x, y, hf + 1e-3], axis=-1)
    return points, (tangent, bitangent, normal)


def visibility(hf, points, frame, local):
    """1 where the ray from points along local (z-up) directions (..., 3) leaves the
    height field within AO_RADIUS, else 0 (ray-marched at the step midpoints)."""
    t, b, n = frame
    d = local[..., :1] * t + local[..., 1:2] * b + local[..., 2:3] * n
    free = np.ones(points.shape[:-1], dtype=bool)
    for k in range(AO_STEPS):
        s = AO_RADIUS * (k + 0.5) / AO_STEPS
        p = points + s * d
        free &= p[..., 2] >= _bilinear(hf, p[..., 0] - 0.5, p[..., 1] - 0.5)   # samples at centres
    return free.astype(np.float64)


def cosine_directions(u1, u2):
    """Cosine-weighted hemisphere directions (z up) from two uniform numbers."""
    r, phi = np.sqrt(u1), 2 * np.pi * u2
    return np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0.0, 1 - u1))], axis=-1)


def ao_reference(hf, strata=AO_STRATA, seed=0):
    """Converged AO: strata^2 stratified cosine directions per pixel, each pixel with
    its own random rotation of the strata grid (Cranley-Patterson)."""
    points, frame = surface(hf)
    shape = hf.shape
    n = shape[0] * shape[1]
    rot = uniform(seed, STREAMS["ao_rotation"], 2 * n).reshape(2, *shape)
    total = np.zeros(shape)
    for i in range(strata):
        for j in range(strata):
            u1 = (i + 0.5) / strata + rot[0]
            u2 = (j + 0.5) / strata + rot[1]
            total += visibility(hf, points, frame, cosine_directions(u1 % 1, u2 % 1))
    return total / strata ** 2


def ao_curve(hf, reference, directions, frames, moving, sigma=BLUR_SIGMA, alpha=ALPHA, images=None):
    """directions: (D, h, w, 3) cosine directions (z up), one per pixel and frame."""
    points, frame = surface(hf)
    return error_curve(lambda local: visibility(hf, points, frame, local), reference,
                       directions, frames, moving, sigma, alpha, images)
