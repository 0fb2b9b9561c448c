"""Mask files: encoding, atomic writing and reading (OpenImageIO and npy).

Integer formats store floor(value * 2^bits) (clipped to 2^bits - 1), so a value of
rank / count gives each level of a frame floor or ceil of count / 2^bits pixels (exactly
count / 2^bits when 2^bits divides the count, e.g. 64x64 in png8; 24x20 in png8 has
levels of 1 and 2 pixels). Float formats store the values as they are, except that
values in [0, 1) are kept below 1 in the file's precision (below_one) and exr-half
clamps to its largest finite value (HALF_MAX).
"""
import json
import math
import os
import pathlib
import re
import shutil
import tempfile

import numpy as np

EXTENSIONS = {"png8": "png", "png16": "png", "exr-half": "exr", "exr-float": "exr",
              "tiff16": "tif"}
PIXEL_TYPES = {"png8": "uint8", "png16": "uint16", "tiff16": "uint16",
               "exr-half": "half", "exr-float": "float"}
BITS = {"uint8": 8, "uint16": 16}
HALF_MAX = 65504.0          # largest finite half: larger values would be stored as +inf
# The largest value below 1 that each float format holds: a value in [0, 1) must not
# round up to 1.0 (float32 rounds 1 - 2^-25, half rounds 1 - 2^-12 up to 1).
BELOW_ONE = {"exr-half": 1.0 - 2.0 ** -11, "exr-float": 1.0 - 2.0 ** -24, "npy": 1.0 - 2.0 ** -24}


def below_one(values, fmt, out=None):
    """Values in [0, 1) as the file will store them: still below 1 after rounding
    (into `out` if given: values itself saves a copy of the volume)."""
    top = BELOW_ONE.get(fmt)
    return values if top is None else np.minimum(values, top, out=out)


def quantize(values, bits):
    """floor(v * 2^bits) as uint8/uint16, clipped to the top level (v = 1 allowed)."""
    top = (1 << bits) - 1
    q = np.clip(np.floor(np.asarray(values, dtype=np.float64) * (1 << bits)), 0, top)
    return q.astype(np.uint8 if bits == 8 else np.uint16)


def _pixels(frame, fmt):
    """(H, W, C) array in the file's pixel type."""
    ptype = PIXEL_TYPES[fmt]
    if ptype in BITS:
        return quantize(frame, BITS[ptype])
    if ptype == "half":         # e.g. an envmap pdf above 65504: the largest half, not inf
        return np.clip(frame, -HALF_MAX, HALF_MAX).astype(np.float16)
    return np.asarray(frame, dtype=np.float32)


def frame_names(depth, fmt):
    digits = max(4, len(str(depth - 1)))
    return [f"mask_{z:0{digits}d}.{EXTENSIONS[fmt]}" for z in range(depth)]


def _write_image(path, frames, fmt, attributes):
    """frames: list of (H, W, C) arrays; more than one becomes subimages."""
    import OpenImageIO as oiio      # ~35 ms: not for npy masks
    h, w, c = frames[0].shape
    spec = oiio.ImageSpec(w, h, c, PIXEL_TYPES[fmt])
    spec.channelnames = ("Y",) if c == 1 else ("R", "G", "B", "A")[:c]
    if fmt.startswith("exr"):
        spec.attribute("compression", "zip")
    # The 4th channel of vector masks is data (pdf), not coverage: store it as given.
    spec.attribute("oiio:UnassociatedAlpha", 1)
    for k, v in attributes.items():
        spec.attribute(k, v)
    specs = [spec] * len(frames)
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), specs if len(specs) > 1 else specs[0]):
        raise OSError(f"cannot write {path}: {oiio.geterror()}")
    try:
        for i, frame in enumerate(frames):
            if i and not out.open(str(path), specs[i], "AppendSubimage"):
                raise OSError(f"cannot append to {path}: {out.geterror()}")
            if not out.write_image(_pixels(frame, fmt)):
                raise OSError(f"cannot write {path}: {out.geterror()}")
    finally:
        out.close()


def write_files(folder, channels, fmt, layout, npy_values):
    """Write the mask files into folder; returns their names.

    channels: (D, H, W, C) values in file order (already in [0, 1] for integer
    formats). npy_values: what mask.npy holds.
    """
    folder = pathlib.Path(folder)
    if fmt == "npy":
        save_npy(folder / "mask.npy", npy_values)
        return ["mask.npy"]
    channels = np.asarray(channels)
    # OpenImageIO stamps EXR and TIFF files with the current time unless told a date:
    # a fixed one keeps the bytes (and sha256, ETag) of one spec the same on every run.
    attrs = {"Software": "stbn", "DateTime": "1970:01:01 00:00:00"}
    if layout == "stack":
        name = f"mask.{EXTENSIONS[fmt]}"
        _write_image(folder / name, list(channels), fmt, attrs)
        return [name]
    names = frame_names(len(channels), fmt)
    for name, frame in zip(names, channels):
        _write_image(folder / name, [frame], fmt, attrs)
    return names


def save_npy(path, values):
    """np.save(path, values as float32), the same bytes, converted a slice of the first
    axis at a time instead of as a float32 copy of the whole volume."""
    values = np.asarray(values)
    header = {"descr": np.lib.format.dtype_to_descr(np.dtype(np.float32)),
              "fortran_order": False, "shape": values.shape}
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, header)
        for part in values if values.ndim > 1 else [values]:
            np.ascontiguousarray(part, dtype=np.float32).tofile(f)


def json_ready(value):
    """value with NaN and inf as None: strict JSON (no NaN token), and n/a in tables
    (e.g. lf_z of one frame at a vector mask's checkpoints)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    return value


def write_json(path, record):
    text = json.dumps(json_ready(record), indent=2, sort_keys=True, allow_nan=False)
    pathlib.Path(path).write_text(text + "\n")


def staging_dir(out_dir):
    """A fresh temporary folder beside out_dir (same file system, so renames are atomic)."""
    out_dir = pathlib.Path(out_dir).absolute()
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    return pathlib.Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))


def publish(staging, out_dir, record="mask.json", listed=None):
    """Move a finished staging folder to out_dir atomically.

    A new out_dir appears whole (one rename). Into an existing folder every file is
    renamed into place, the record (mask.json, or a scene's scene.json) last, so no
    file is ever seen half written; files of what it replaces (listed(old record) -
    default: the record's "files") that the new one lacks are removed, other files are
    left alone.
    """
    staging, out_dir = pathlib.Path(staging), pathlib.Path(out_dir).absolute()
    try:
        os.rename(staging, out_dir)
        return
    except OSError:
        if not out_dir.is_dir():
            raise
    names = sorted(os.listdir(staging), key=lambda n: n == record)
    stale = set(_listed_files(out_dir / record, listed or _record_files)) - set(names)
    for name in names:
        os.replace(staging / name, out_dir / name)
    for name in stale:          # files of what this one replaced; nothing else
        (out_dir / name).unlink(missing_ok=True)
    shutil.rmtree(staging, ignore_errors=True)


def _record_files(record):
    return [f["name"] for f in record.get("files", [])]


def _listed_files(record_path, listed):
    """Plain file names that an old record lists, or none."""
    try:
        return [n for n in listed(json.loads(record_path.read_text())) if pathlib.Path(n).name == n]
    except (OSError, ValueError, AttributeError, KeyError, TypeError):
        return []


def _frame_number(path):
    m = re.search(r"(\d+)\D*$", path.stem + ".")
    return int(m.group(1)) if m else -1


def _read_image(path):
    """All subimages of an image file as float arrays (H, W, C), ints scaled by 2^-bits."""
    import OpenImageIO as oiio
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)    # channels as stored, never premultiplied
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        raise OSError(f"cannot read {path}: {oiio.geterror()}")
    frames = []
    try:
        sub = 0
        while inp.seek_subimage(sub, 0):
            spec = inp.spec()
            ptype = str(spec.format)
            data = inp.read_image(ptype if ptype in BITS else "float")
            if data is None:
                raise OSError(f"cannot read {path}: {inp.geterror()}")
            data = np.asarray(data, dtype=np.float64)
            if ptype in BITS:
                data = data / (1 << BITS[ptype])
            frames.append(data.reshape(spec.height, spec.width, spec.nchannels))
            sub += 1
    finally:
        inp.close()
    return frames


def load_channels(path):
    """The frames (subimages) of one image file as (D, H, W, C) floats, channels as
    stored (load_mask would read a grey-looking RGB as one channel)."""
    return np.stack(_read_image(path))


def load_mask(path):
    """A mask as float array (D, H, W) or (D, H, W, C) from our outputs or other tools':
    a .npy file, an image (subimages = frames), or a folder of npy / per-frame images."""
    path = pathlib.Path(path)
    if path.is_dir():
        if (path / "mask.npy").exists():
            return load_mask(path / "mask.npy")
        images = sorted((p for p in path.iterdir() if p.suffix.lower() in
                         (".png", ".exr", ".tif", ".tiff", ".hdr", ".jpg") and not p.name.startswith(".")),
                        key=lambda p: (_frame_number(p), p.name))
        if not images:
            raise OSError(f"{path}: no mask.npy or images in this folder")
        frames = [f for p in images for f in _read_image(p)]
    elif path.suffix.lower() == ".npy":
        data = np.load(path)
        return data.astype(np.float64) if data.ndim in (3, 4) else data.astype(np.float64)[None]
    else:
        frames = _read_image(path)
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise OSError(f"{path}: frames differ in size ({sorted(shapes)})")
    mask = np.stack(frames)
    if mask.shape[-1] == 1:
        return mask[..., 0]
    if mask.shape[-1] in (3, 4) and np.allclose(mask[..., 0], mask[..., 1]) and np.allclose(mask[..., 0], mask[..., 2]):
        return mask[..., 0]      # a grey mask saved as RGB(A)
    return mask
