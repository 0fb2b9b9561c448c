"""Masks that stbn did not make (another tool's npy or images), read for `analyze` and
`points`: values that would make the figures lie are refused or brought to what the
figures assume (scalars in [0, 1], no constant parts), and every such decision is a
note that the report prints.

read() raises BadMask naming the path or the flag (the CLI's one line, exit 2).
"""
import math
import pathlib

import numpy as np

from stbn import masks

KINDS = ("scalar", "vector")    # --kind: how the last axis of a 4-D array is read
MAX_LISTED = 8                  # frames / channels named in one line


class BadMask(ValueError):
    """A mask the figures cannot be computed for, or a --shape / --kind that does not
    fit it: field is "path" or the flag, message what is wrong."""

    def __init__(self, field, message):
        super().__init__(f"{field}: {message}")
        self.field, self.message = field, message


def _spread(values, axis):
    """max - min along axis, as floats (no wrap-around of small integer types)."""
    return values.max(axis=axis).astype(np.float64) - values.min(axis=axis)


def _listed(indices):
    shown = ", ".join(str(i) for i in indices[:MAX_LISTED])
    return shown + (f" and {len(indices) - MAX_LISTED} more" if len(indices) > MAX_LISTED else "")


def read_npy(path):
    """A .npy file's array as stored, if it can hold a mask: numbers, not empty, 2-D to 4-D."""
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, EOFError) as e:        # object arrays, pickles, truncated files
        raise BadMask("path", f"not a numeric .npy array ({e})") from None
    if not isinstance(data, np.ndarray) or data.dtype.kind not in "iuf":
        raise BadMask("path", f"holds {getattr(data, 'dtype', type(data).__name__)} values; "
                      "a mask holds integers or floats")
    if data.size == 0:
        raise BadMask("path", f"is empty (shape {data.shape})")
    if data.ndim not in (2, 3, 4):
        raise BadMask("path", f"a {data.ndim}-D array {data.shape}; a mask is (H, W), (D, H, W), "
                      "(D, H, W, C) or a 4-D scalar mask's (T, D, H, W)")
    return data


def read_values(path):
    """The values of a mask file or folder as stored: npy arrays in their own dtype,
    images as floats (integer pixels over 2^bits, stbn.masks)."""
    path = pathlib.Path(path)
    npy = path / "mask.npy" if path.is_dir() else path
    if npy.suffix.lower() == ".npy" and npy.exists():
        return read_npy(npy)
    return masks.load_mask(path)


def check_finite(values):
    """BadMask naming the frames (first axis) with NaN or inf values."""
    if values.dtype.kind != "f":
        return
    bad = ~np.isfinite(values)
    if bad.any():
        frames = np.flatnonzero(bad.reshape(len(values), -1).any(axis=1)).tolist()
        raise BadMask("path", f"{int(bad.sum())} values are not finite (NaN or inf), in frame(s) "
                      f"{_listed(frames)} of {len(values)}")


def parse_shape(text):
    """--shape: WxHxD or WxHxDxT (the order of --size) as a list of ints >= 1."""
    parts = str(text).lower().split("x")
    if len(parts) not in (3, 4) or not all(p.isdigit() and int(p) > 0 for p in parts):
        raise ValueError(f"must be WxHxD or WxHxDxT with integers >= 1, got {text!r}")
    return [int(p) for p in parts]


def _arrange(values, shape, kind, notes):
    """(values, four_d): the array as (D, H, W), (D, H, W, C) or, four_d, (T, D, H, W)."""
    if shape is not None:
        count = math.prod(shape)
        if kind == "vector":
            if len(shape) != 3 or values.size % count or not 1 <= values.size // count <= 4:
                raise BadMask("--shape", f"{values.size} values are not 1 to 4 components of "
                              f"{'x'.join(map(str, shape))} (--kind vector takes WxHxD)")
            c = values.size // count
            notes.append(f"read as --shape {'x'.join(map(str, shape))} with {c} component(s)")
            return values.reshape(*shape[::-1], c), False
        if values.size != count:
            raise BadMask("--shape", f"{values.size} values do not make {'x'.join(map(str, shape))} "
                          f"({count} values)")
        notes.append(f"read as --shape {'x'.join(map(str, shape))}")
        return values.reshape(shape[::-1]), len(shape) == 4 and shape[3] > 1
    if values.ndim == 2:
        notes.append(f"read the 2-D array {values.shape} as one frame (H, W)")
        return values[None], False
    if values.ndim == 3:
        if kind == "vector":
            raise BadMask("--kind", f"vector needs a 4-D array (D, H, W, C), got shape {values.shape}")
        return values, False
    t, d, h, w = values.shape
    if kind == "vector" or (kind is None and w <= 4):
        notes.append(f"read the 4-D array {values.shape} as (D, H, W, C): {t} frames of {d}x{h} "
                     f"with {w} component(s); --kind scalar reads it as a 4-D scalar mask")
        return values, False
    notes.append(f"read the 4-D array {values.shape} as a 4-D scalar mask (T, D, H, W), size "
                 f"{w}x{h}x{d}x{t}; --kind vector reads it as (D, H, W, C)")
    return values, True


def _drop_constant(values, four_d, notes):
    """Constant channels (an image's unused B and A, a grey + alpha file's alpha) and
    constant frames would count as perfect components or frames: left out."""
    channels = values.reshape(-1, 1 if four_d or values.ndim == 3 else values.shape[-1])
    if _spread(channels, 0).max() == 0:
        raise BadMask("path", f"every value is {channels.flat[0]:g}: a constant mask has no figures")
    if values.ndim == 4 and not four_d:
        spread = _spread(channels, 0)
        constant = np.flatnonzero(spread == 0).tolist()
        if constant:
            notes.append(f"channel(s) {_listed(constant)} constant: left out")
            values = values[..., spread > 0]
            if values.shape[-1] == 1:
                values = values[..., 0]
    if four_d:
        return values
    constant = np.flatnonzero(_spread(values.reshape(len(values), -1), 1) == 0).tolist()
    if constant:
        notes.append(f"frame(s) {_listed(constant)} of {len(values)} constant: left out")
        values = np.delete(values, constant, axis=0)
    return values


def _to_unit(values, four_d, notes):
    """Scalars into [0, 1], as the thresholds of the temporal error and the histogram
    assume: whole numbers as ranks (over their count) or 8/16-bit levels (over 2^bits);
    other values outside [0, 1] are refused. Vector components: integers over 2^bits,
    floats as they are (their figures do not depend on the value range)."""
    lo, hi = float(values.min()), float(values.max())
    scalar = values.ndim == 3 or four_d
    whole = values.dtype.kind in "iu" or bool(np.all(values == np.floor(values)))
    if values.dtype.kind == "f" and (not scalar or 0 <= lo and hi <= 1):
        return values.astype(np.float64)
    if not whole:
        raise BadMask("path", f"values span [{lo:g}, {hi:g}], outside [0, 1] and not whole numbers: "
                      "scale them to [0, 1] first")
    if lo < 0:
        raise BadMask("path", f"whole-number values span [{lo:g}, {hi:g}]: negative values are neither "
                      "ranks nor 8/16-bit levels")
    frame = math.prod(values.shape[-2:]) if scalar else None
    what = ("integer" if values.dtype.kind in "iu" else "whole-number") + f" values {lo:g}..{hi:g}"
    if scalar and hi + 1 == frame:
        scale, how = frame, f"per-frame ranks: divided by their count {frame}"
    elif scalar and hi + 1 == values.size:
        scale, how = values.size, f"volume ranks: divided by their count {values.size}"
    elif hi < 256:
        scale, how = 256, "8-bit levels: divided by 2^8"
    elif hi < 65536:
        scale, how = 65536, "16-bit levels: divided by 2^16"
    else:
        raise BadMask("path", f"{what} are neither ranks 0..N-1 of a frame or of the volume nor "
                      "8/16-bit levels: scale them to [0, 1] first")
    notes.append(f"read {what} as {how}")
    return values.astype(np.float64) / scale


def read(path, shape=None, kind=None):
    """(mask, four_d, notes) of another tool's mask file or folder: float64 (D, H, W),
    (D, H, W, C) or, four_d, (T, D, H, W). shape (--shape, a list) and kind (--kind)
    say how to read an array whose shape does not."""
    notes = []
    values = read_values(path)
    check_finite(values)
    values, four_d = _arrange(values, shape, kind, notes)
    values = _drop_constant(values, four_d, notes)
    return _to_unit(values, four_d, notes), four_d, notes
