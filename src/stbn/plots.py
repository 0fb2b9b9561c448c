"""PNG figures of masks and error curves (matplotlib, the optional extra stbn[plot]).

What a rendering engineer looks at: one frame, the pixels below a 10% threshold (a
point set that should look evenly spread, one pixel per point), the XY power spectrum
(a dark centre: little low-frequency power), a ZY slice through time and its spectrum,
the radially averaged XY spectrum beside white noise's and the histogram of values;
and error curves against frames or run time. Every PNG is written atomically.
"""
import pathlib

import numpy as np

from stbn import masks

MISSING = "--plot needs matplotlib: pip install 'stbn[plot]'"


class PlotUnavailable(ImportError):
    """matplotlib is not installed; str() is the one line to show."""


def pyplot():
    try:
        import matplotlib
    except ImportError:
        raise PlotUnavailable(MISSING) from None
    matplotlib.use("Agg")                 # files only, never a window
    import matplotlib.pyplot as plt
    return plt


def save(fig, path):
    """fig as a PNG at path, atomically (a temporary file renamed into place)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with masks.atomic_path(path, ".png") as tmp:
            fig.savefig(tmp, format="png", dpi=100)
    finally:
        pyplot().close(fig)
    return path


def log_spectrum(images):
    """log10 of the mean power spectrum of images (..., A, B), DC removed, centred."""
    a = np.asarray(images, dtype=np.float64)
    a = a - a.mean(axis=(-2, -1), keepdims=True)
    power = (np.abs(np.fft.fft2(a)) ** 2).reshape((-1,) + a.shape[-2:]).mean(axis=0)
    power[0, 0] = np.nan                  # DC: shown blank
    return np.fft.fftshift(np.log10(power + 1e-12))


def threshold_points(frame, share=0.1):
    """(ys, xs) of the pixels holding the lowest `share` of the frame's values."""
    flat = frame.ravel()
    count = max(1, int(round(share * flat.size)))
    idx = np.argsort(flat, kind="stable")[:count]
    return np.unravel_index(idx, frame.shape)


def radial_spectrum(images):
    """(frequencies in cycles/px, mean power per ring) of the XY power spectrum of
    images (..., A, B), DC left out, as a share of the mean: white noise is flat at 1."""
    a = np.asarray(images, dtype=np.float64)
    a = a - a.mean(axis=(-2, -1), keepdims=True)
    power = (np.abs(np.fft.fft2(a)) ** 2).reshape((-1,) + a.shape[-2:]).mean(axis=0)
    fy, fx = np.meshgrid(np.fft.fftfreq(a.shape[-2]), np.fft.fftfreq(a.shape[-1]), indexing="ij")
    radius = np.hypot(fy, fx).ravel()
    step = 1.0 / max(a.shape[-2:])
    ring = np.rint(radius / step).astype(int)
    keep = ring > 0
    if not keep.any():                               # 1x1 frames: DC only, no ring
        return np.array([]), np.array([])
    sums = np.bincount(ring[keep], power.ravel()[keep])
    counts = np.bincount(ring[keep])
    used = counts > 0
    mean = power.ravel()[keep].mean()
    return np.flatnonzero(used) * step, sums[used] / counts[used] / (mean if mean > 0 else 1.0)


def mask_figure(volume, title, path):
    """Seven panels of one scalar volume (D, H, W)."""
    plt = pyplot()
    h, w = volume.shape[1:]
    fig, ax = plt.subplots(1, 7, figsize=(24, 3.8))
    ax[0].imshow(volume[0], cmap="gray", interpolation="nearest")
    ax[0].set_title("frame 0")
    ys, xs = threshold_points(volume[0])
    on = np.ones((h, w))
    on[ys, xs] = 0.0                                 # one black pixel per point
    ax[1].imshow(on, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
    ax[1].set_title(f"10% threshold ({len(xs)} points)")
    ax[2].imshow(log_spectrum(volume), cmap="magma", interpolation="nearest")
    ax[2].set_title("DFT(XY) log power, mean of frames")
    zy = volume[:, :, w // 2]                          # (D, H): time down, y across
    ax[3].imshow(zy, cmap="gray", interpolation="nearest", aspect="auto")
    ax[3].set_title(f"ZY slice at x = {w // 2}")
    ax[3].set_ylabel("frame")
    ax[4].imshow(log_spectrum(np.moveaxis(volume, 2, 0)), cmap="magma",
                 interpolation="nearest", aspect="auto")
    ax[4].set_title("DFT(ZY) log power, mean of x")
    for a in ax[:5]:
        a.set_xticks([])
        a.set_yticks([])
    f, ring = radial_spectrum(volume)
    ax[5].plot(f, ring, color="C0", label="this mask")
    ax[5].axhline(1.0, color="0.5", linestyle="--", label="white noise")
    ax[5].set_xlabel("cycles / px")
    ax[5].set_title("XY power, radial mean (mean = 1)")
    ax[5].legend(fontsize=8)
    ax[6].hist(np.ravel(volume), bins=64, range=(0.0, 1.0) if 0 <= volume.min() and volume.max() <= 1 else None,
               color="C0")
    ax[6].axhline(volume.size / 64, color="0.5", linestyle="--", label="flat")
    ax[6].set_title("histogram of values (64 bins)")
    ax[6].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return save(fig, path)


def curves_figure(curves, path, title, xlabel="frame", ylabel="error", log=True):
    """curves: name -> sequence of y (against 0..n-1) or (x, y)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, c in curves.items():
        x, y = c if isinstance(c, tuple) else (np.arange(len(c)), c)
        if len(y):
            ax.plot(x, y, label=name, marker="." if len(y) < 40 else None)
    if log:
        _log_axis(ax)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return save(fig, path)


def _log_axis(ax):
    """A log y axis that labels its minor ticks where it spans under two decades (an
    error curve from 8e-2 to 1.2e-2 had no label below 2e-2) and starts at a power of
    ten, so the lowest values have a label to read them by."""
    from matplotlib.ticker import LogFormatterSciNotation
    ax.set_yscale("log")
    low, high = ax.get_ylim()
    if low > 0:
        ax.set_ylim(10.0 ** np.floor(np.log10(low)), high)
    ax.yaxis.set_minor_formatter(LogFormatterSciNotation(labelOnlyBase=False, minor_thresholds=(2, 0.5)))


def checkpoints_figure(checkpoints, offset, path, title):
    """Energy and (where recorded) the temporal error against run time."""
    plt = pyplot()
    t = np.array([c["seconds"] for c in checkpoints]) + offset
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.plot(t, [c["energy"] for c in checkpoints], marker=".", color="C0", label="energy")
    ax.set_xlabel("run time (s)")
    ax.set_ylabel("normalised energy", color="C0")
    ax.ticklabel_format(axis="y", useOffset=False)
    err = [c.get("fast_error_last") for c in checkpoints]
    if any(e is not None for e in err):
        ax2 = ax.twinx()
        ax2.plot([x for x, e in zip(t, err) if e is not None], [e for e in err if e is not None],
                 marker=".", color="C1", label="temporal error @ last frame")
        ax2.set_ylabel("temporal error @ last frame", color="C1")
        ax2.ticklabel_format(axis="y", useOffset=False)   # not 1e-7+6.61466e-1
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return save(fig, path)


def baseline_curves(mask, filter_xy, filter_z, device=None):
    """Temporal error curves of the baselines of mask's size: white, bn2d and
    bn2d-golden for scalar masks; for vector masks white only, as the mask's own
    values in a random arrangement per frame (the same value set)."""
    from stbn import analysis, baselines
    from stbn.kinds import KINDS
    from stbn.spec import normalize
    v = np.asarray(mask, dtype=np.float64)
    d, h, w = v.shape[:3]
    if v.ndim == 3:
        out = {}
        for kind in ("white", "bn2d", "bn2d-golden"):
            spec = normalize({"kind": kind, "size": [w, h, d]})
            values = KINDS[kind].run(spec, device=device)["values"]
            out[kind] = analysis.temporal_error(values, filter_xy, filter_z)
        return out
    order = baselines.white_ranks((w, h, d), 0).reshape(d, h * w)
    shuffled = np.take_along_axis(v.reshape(d, h * w, -1), order[..., None], axis=1)
    return {"white (values shuffled)": analysis.temporal_error(shuffled.reshape(v.shape),
                                                               filter_xy, filter_z)}


def analysis_figures(mask, record, out_dir, filter_xy, filter_z, device=None):
    """The PNGs of `stbn analyze --plot`: mask panels per component, the temporal error
    beside the baselines, and error against run time for anytime engines. Returns
    the paths written and notes on figures left out."""
    from stbn.kernels.temporal_error import TooLarge
    out_dir = pathlib.Path(out_dir)
    v = np.asarray(mask, dtype=np.float64)
    spec = record.get("spec") or {}
    name = f"{spec.get('kind', 'mask')} {'x'.join(str(s) for s in v.shape[2::-1][:3])}"
    paths, notes = [], []
    if v.ndim == 3:
        paths.append(mask_figure(v, name, out_dir / "mask.png"))
    else:
        for c in range(v.shape[-1]):
            paths.append(mask_figure(v[..., c], f"{name}, component {c}", out_dir / f"mask_c{c}.png"))
    from stbn import analysis
    try:
        curves = {"this mask": analysis.temporal_error(v, filter_xy, filter_z)}
        curves.update(baseline_curves(v, filter_xy, filter_z, device))
        paths.append(curves_figure(curves, out_dir / "temporal_error.png",
                                   f"{name}: temporal error ({filter_xy} + {filter_z})"))
    except TooLarge as e:
        notes.append(f"temporal_error.png: no figure: {e}")
    points = (record.get("engine") or {}).get("checkpoints")
    if points:
        t = record.get("timings") or {}
        offset = sum(t.get(k, 0.0) for k in ("draw", "start", "setup"))
        paths.append(checkpoints_figure(points, offset, out_dir / "error_vs_time.png",
                                        f"{name}: optimisation against run time"))
    else:
        notes.append("error_vs_time.png: no checkpoints in mask.json (not an anytime engine)")
    return paths, notes
