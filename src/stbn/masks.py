"""Mask files: encoding, atomic writing and reading (OpenImageIO and npy).

Integer formats store floor(value * 2^bits) (clipped to 2^bits - 1), so a value of
rank / count gives each level of a frame floor or ceil of count / 2^bits pixels (exactly
count / 2^bits when 2^bits divides the count, e.g. 64x64 in png8; 24x20 in png8 has
levels of 1 and 2 pixels). Float formats store the values as they are, except that
values in [0, 1) stay below 1 in the file's precision (below_one: half rounds them
down) and exr-half clamps to its largest finite value (HALF_MAX).
"""
import contextlib
import json
import math
import os
import pathlib
import re
import secrets
import shutil

import numpy as np

EXTENSIONS = {"png8": "png", "png16": "png", "exr-half": "exr", "exr-float": "exr",
              "tiff16": "tif"}
PIXEL_TYPES = {"png8": "uint8", "png16": "uint16", "tiff16": "uint16",
               "exr-half": "half", "exr-float": "float"}
BITS = {"uint8": 8, "uint16": 16}
# Mask texels are linear data, not colours: a PNG carries no sRGB, gAMA or cHRM chunk
# (OpenImageIO writes all three unless told the data has no colour space, "Raw"), so
# engines and image tools read its numbers as they are. EXR and TIFF get no such tag.
PNG_COLORSPACE = "Raw"
HALF_MAX = 65504.0          # largest finite half: larger values would be stored as +inf
# Values in [0, 1) in a float file or texture: float32 (npy, exr-float, R32F) rounds to
# nearest, its top value kept below 1 (1 - 2^-25 would round up to 1.0); half (exr-half,
# R16F) rounds down to its grid, as integer formats floor, so no value reaches 1.0 and
# levels are as even as the grid allows (4096 ranks a frame: two on every half value
# above 0.5, where rounding to nearest gave 3 and 1 by turns).
FLOAT_TOP = 1.0 - 2.0 ** -24
PRECISION = {"exr-half": "half", "half": "half",
             "exr-float": "float", "npy": "float", "float": "float"}


def below_one(values, fmt, out=None):
    """Values in [0, 1) as the file will store them, below 1 (fmt: a mask format or a
    texture storage; integer ones are left as they are). Into `out` if given: values
    itself saves a copy of the volume."""
    precision = PRECISION.get(fmt)
    if precision == "float":
        return np.minimum(values, FLOAT_TOP, out=out)
    if precision != "half":
        return values
    half = np.asarray(values).astype(np.float16)
    half = np.where(half > values, np.nextafter(half, np.float16(0)), half)
    if out is None:
        return half.astype(np.asarray(values).dtype)
    out[...] = half
    return out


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


def frame_names(depth, fmt, stem=None):
    """mask_0000.EXT ... or, with a stem (names nvidia), STEM_0.png ... unpadded, as the
    pack names its frames."""
    if stem:
        return [f"{stem}_{z}.{EXTENSIONS[fmt]}" for z in range(depth)]
    digits = max(4, len(str(depth - 1)))
    return [f"mask_{z:0{digits}d}.{EXTENSIONS[fmt]}" for z in range(depth)]


def nvidia_stem(spec):
    """The file name stem of a spec in NVIDIA's STBN pack (names nvidia), e.g.
    stbn_vec2_2Dx1D_128x128x64; ValueError (one line) where the pack has no such file."""
    kind, size = spec["kind"], spec["size"]
    if len(size) == 4:
        raise ValueError("the pack's scalar masks are 3-D (WxHxDx1); got a 4-D size")
    shape = "x".join(map(str, size))
    if kind == "scalar":
        return f"stbn_scalar_2Dx1Dx1D_{shape}x1"
    if kind == "vector" and spec["dim"] <= 3 and spec["range"] == "signed":
        return f"stbn_vec{spec['dim']}_2Dx1D_{shape}"
    if kind == "unitvec":
        return f"stbn_unitvec{spec['dim']}_2Dx1D_{shape}"
    if kind == "cosine":
        return f"stbn_unitvec3_cosine_2Dx1D_{shape}"
    raise ValueError("the pack has scalar, vector (dim 1-3, range signed), unitvec (dim 1-3) "
                     f"and cosine masks; got {kind}"
                     + (f" dim {spec['dim']} range {spec['range']}" if kind == "vector" else ""))


# OpenImageIO stamps EXR and TIFF files with the current time unless told a date: a
# fixed one keeps the bytes (and sha256, ETag) of one spec the same on every run.
FILE_ATTRIBUTES = {"Software": "stbn", "DateTime": "1970:01:01 00:00:00"}


def _write_image(path, frames, fmt, attributes):
    """frames: list of (H, W, C) arrays; more than one becomes subimages."""
    import OpenImageIO as oiio      # ~35 ms: not for npy masks
    h, w, c = frames[0].shape
    spec = oiio.ImageSpec(w, h, c, PIXEL_TYPES[fmt])
    spec.channelnames = ("Y",) if c == 1 else ("R", "G", "B", "A")[:c]
    if fmt.startswith("exr"):
        spec.attribute("compression", "zip")
    if EXTENSIONS[fmt] == "png":
        spec.attribute("oiio:ColorSpace", PNG_COLORSPACE)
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


def write_files(folder, channels, fmt, layout, npy_values, stem=None):
    """Write the mask files into folder; returns their names.

    channels: (D, H, W, C) values in file order (already in [0, 1] for integer
    formats). npy_values: what mask.npy holds. stem: frame files STEM_0 ... (names nvidia).
    """
    folder = pathlib.Path(folder)
    if fmt == "npy":
        save_npy(folder / "mask.npy", npy_values)
        return ["mask.npy"]
    channels = np.asarray(channels)
    if layout == "stack":
        name = f"mask.{EXTENSIONS[fmt]}"
        _write_image(folder / name, list(channels), fmt, FILE_ATTRIBUTES)
        return [name]
    names = frame_names(len(channels), fmt, stem)
    for name, frame in zip(names, channels):
        _write_image(folder / name, [frame], fmt, FILE_ATTRIBUTES)
    return names


def write_image(path, frame, fmt="png8"):
    """One (H, W, C) frame of values in [0, 1] as an image file at path, written as
    mask files are (linear: a PNG has no colour chunks) and atomically."""
    path = pathlib.Path(path)
    with atomic_path(path, path.suffix) as tmp:
        _write_image(tmp, [np.asarray(frame)], fmt, FILE_ATTRIBUTES)
    return path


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


def _fresh(parent, prefix, suffix, make):
    """make(path) for a new random name in parent; tempfile's folders and files are 0700
    and 0600, which another user of a shared drive cannot read: these honour the umask."""
    for _ in range(100):
        path = pathlib.Path(parent) / f"{prefix}{secrets.token_hex(6)}{suffix}"
        try:
            return make(path)
        except FileExistsError:
            continue
    raise FileExistsError(f"{parent}: no free temporary name")


def temp_dir(parent, prefix):
    """A new folder in parent, mode 0777 less the umask."""
    return _fresh(parent, prefix, "", lambda path: os.mkdir(path) or path)


def temp_file(parent, prefix, suffix=""):
    """(fd, path) of a new file in parent open for writing, mode 0666 less the umask."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0)
    return _fresh(parent, prefix, suffix, lambda path: (os.open(path, flags, 0o666), path))


@contextlib.contextmanager
def atomic_path(path, suffix=""):
    """The path of a new temporary file beside path (mode 0666 less the umask) for the
    block to write; renamed onto path when the block ends, removed if it fails, so no
    reader ever sees half a file."""
    path = pathlib.Path(path)
    fd, tmp = temp_file(path.parent, f".{path.name}.", suffix)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise


def staging_dir(out_dir):
    """A fresh temporary folder beside out_dir (same file system, so renames are atomic)."""
    out_dir = pathlib.Path(out_dir).absolute()
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    return temp_dir(out_dir.parent, f".{out_dir.name}.")


def publish(staging, out_dir, record="mask.json", listed=None):
    """Move a finished staging folder to out_dir atomically.

    A new out_dir appears whole (one rename). Into an existing folder (which keeps its
    mode, owner and group) every file is renamed into place, the record (mask.json, or
    a scene's scene.json) last, so no file is ever seen half written; files of what it
    replaces (listed(old record) - default: the record's "files") that the new one
    lacks are removed, other files are left alone.
    """
    staging, out_dir = pathlib.Path(staging), pathlib.Path(out_dir).absolute()
    if not out_dir.is_dir():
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
