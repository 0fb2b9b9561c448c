"""What an uploaded mask's files must be, checked without making the mask again: the
names generate() writes for the spec, each file's format, shape and pixel type, and
values that the spec's kind and encoding can give. Scalar masks are checked exactly:
every frame (with ranks=slice) or the volume holds each level rank / count once, as
the format stores it. Vector masks: value ranges, unit length of directions, each
frame's values distributed as the kind draws them (_spread; envmap excepted), the
unused channels and the pdf channel as the encoding writes them.

`stbn serve --verify-uploads N` also makes 1 in N uploaded masks again here and
compares the bytes (same_as_local).
"""
import math
import pathlib
import tempfile

import numpy as np

from stbn import masks
from stbn.kinds import KINDS

DIRECTIONS = ("unitvec", "hemisphere", "cosine", "envmap")   # unit vectors
UPPER = ("hemisphere", "cosine")                              # z >= 0
CONSTANT_PDF = ("vector", "unitvec", "hemisphere")
IMAGE_FORMATS = {"png": "png", "exr": "openexr", "tif": "tiff"}   # OpenImageIO's names


class Refused(ValueError):
    """An upload that is not the spec's mask; str() is one line naming the file."""


def file_names(spec):
    """The names of the files that generate() writes for spec, sorted."""
    fmt = spec["format"]
    if fmt == "npy":
        return ["mask.npy"]
    if spec["layout"] == "stack":
        return [f"mask.{masks.EXTENSIONS[fmt]}"]
    return masks.frame_names(math.prod(spec["size"][2:]), fmt)


def check_files(spec, folder):
    """Raise Refused unless the mask files in folder are what spec can give."""
    kind = KINDS[spec["kind"]]
    w, h = spec["size"][:2]
    frames, fmt = math.prod(spec["size"][2:]), spec["format"]
    folder = pathlib.Path(folder)
    if fmt == "npy":
        comps = (kind.components(spec),) if kind.vector else ()
        data = _npy(folder / "mask.npy", tuple(spec["size"][::-1]) + comps)
        parts = [("mask.npy", data.reshape(frames, h, w, -1))]
    else:
        per_file = frames if spec["layout"] == "stack" else 1
        parts = [(n, _image(folder / n, w, h, 4 if kind.vector else 1, fmt, per_file))
                 for n in file_names(spec)]
    if not kind.vector and spec.get("ranks", "slice") == "volume" and len(parts) > 1:
        parts = [(f"{parts[0][0]} .. {parts[-1][0]}", np.concatenate([d for _, d in parts]))]
    for name, data in parts:
        if kind.vector:
            _vector(spec, kind, data, name)
        else:
            _ranks(spec, data, name)


def _npy(path, shape):
    """The float32 values of an npy file as save_npy writes it (version 1.0, C order)."""
    with open(path, "rb") as f:
        try:
            if np.lib.format.read_magic(f) != (1, 0):
                raise ValueError("not version 1.0")
            got, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        except ValueError as e:
            raise Refused(f"{path.name}: not an npy file as this server writes them ({e})") from None
        if got != shape or fortran or dtype != np.dtype("<f4"):
            raise Refused(f"{path.name}: must hold float32 of shape {shape} in C order, "
                          f"got {dtype} of shape {got}{' in Fortran order' if fortran else ''}")
        data = np.fromfile(f, dtype="<f4", count=math.prod(shape))
        if data.size != math.prod(shape) or f.read(1):
            raise Refused(f"{path.name}: its size does not match its header")
    return data


def _image(path, w, h, channels, fmt, subimages):
    """(subimages, h, w, channels) pixels of an image file, in the file's pixel type."""
    import OpenImageIO as oiio
    ptype = masks.PIXEL_TYPES[fmt]
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)    # channels as stored
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        raise Refused(f"{path.name}: not an image that can be read ({_line(oiio.geterror())})")
    frames = []
    try:
        if inp.format_name() != IMAGE_FORMATS[masks.EXTENSIONS[fmt]]:
            raise Refused(f"{path.name}: must be a {fmt} file, got {inp.format_name()}")
        while inp.seek_subimage(len(frames), 0):
            s = inp.spec()
            if (s.width, s.height, s.depth, s.nchannels, str(s.format)) != (w, h, 1, channels, ptype) \
                    or len(frames) >= subimages:
                raise Refused(f"{path.name}: must hold {subimages} image(s) of {w}x{h} pixels with "
                              f"{channels} {ptype} channel(s), got {s.width}x{s.height} with "
                              f"{s.nchannels} {s.format} (image {len(frames) + 1})")
            data = inp.read_image(0, 0, 0, channels, ptype)
            if data is None:
                raise Refused(f"{path.name}: cannot be read ({_line(inp.geterror())})")
            frames.append(np.asarray(data).reshape(h, w, channels))
    finally:
        inp.close()
    if len(frames) != subimages:
        raise Refused(f"{path.name}: must hold {subimages} image(s), got {len(frames)}")
    return np.stack(frames)


def _line(text):
    """An image library's message as one short line."""
    return " ".join(str(text).split())[:160]


def _stored(values, fmt):
    """values in [0, 1] as the file stores them (masks.write_files)."""
    return values.astype(np.float32) if fmt == "npy" else masks._pixels(values, fmt)


def _ranks(spec, data, name):
    """Each level rank / count exactly once per frame (ranks=slice) or in the volume."""
    fmt = spec["format"]
    per_frame = spec.get("ranks", "slice") == "slice"     # the baselines rank per frame
    groups = data.reshape(len(data), -1) if per_frame else data.reshape(1, -1)
    n = groups.shape[1]
    levels = np.sort(_stored(masks.below_one(np.arange(n) / n, fmt), fmt))
    bad = np.flatnonzero((np.sort(groups, axis=1) != levels).any(axis=1))
    if bad.size:
        where = (f"frame {bad[0]}" if len(groups) > 1 else "the frame") if per_frame else "the volume"
        raise Refused(f"{name}: {where} does not hold each of the {n} ranks once "
                      f"(values rank / {n}, as {fmt} stores them)")


def _vector(spec, kind, data, name):
    fmt, c = spec["format"], kind.components(spec)
    bits = masks.BITS.get(masks.PIXEL_TYPES.get(fmt))
    values = data.astype(np.float64)
    if not np.isfinite(values).all():
        raise Refused(f"{name}: holds values that are not finite")
    step = 0.0
    if bits:                        # levels back to [0, 1), signed components to [-1, 1]
        values /= 1 << bits
        step = 2.0 ** -bits
    comps = values[..., :c]
    if bits and kind.signed(spec):
        comps, step = comps * 2 - 1, 2 * step
    tol = step + {"exr-half": 2.0 ** -10, "npy": 1e-6, "exr-float": 1e-6}.get(fmt, 0.0)
    if not kind.signed(spec):       # [0, 1), kept below 1 in the file's precision
        if comps.min() < 0 or comps.max() >= 1:
            raise Refused(f"{name}: components must lie in [0, 1)")
    else:                           # rounding may take a direction's component past 1
        slack = tol if spec["kind"] in DIRECTIONS else 0.0
        if comps.min() < -1 - slack or comps.max() > 1 + slack:
            raise Refused(f"{name}: components must lie in [-1, 1]")
    if spec["kind"] in DIRECTIONS:
        length = np.sqrt((comps ** 2).sum(axis=-1))
        if np.abs(length - 1).max() > tol * math.sqrt(c) * 2:
            raise Refused(f"{name}: directions must have unit length (off by up to "
                          f"{np.abs(length - 1).max():.3g})")
        if spec["kind"] in UPPER and comps[..., 2].min() < -tol:
            raise Refused(f"{name}: directions must point into the upper hemisphere (z >= 0)")
    _spread(spec, comps, name, tol)
    if fmt == "npy" or c == 4:
        return
    unused = data[..., c:3]         # an unused component reads as 0
    zero = _stored(np.array(0.5 if bits and kind.signed(spec) else 0.0), fmt)
    if unused.size and (unused != zero).any():
        raise Refused(f"{name}: unused channels must hold 0 as {fmt} stores it")
    alpha = values[..., 3]
    if spec["kind"] in CONSTANT_PDF:     # A = pdf / max pdf = 1, or the constant raw pdf
        if bits and (data[..., 3] != _stored(np.array(1.0), fmt)).any() or \
                not bits and (alpha.min() <= 0 or alpha.min() != alpha.max()):
            raise Refused(f"{name}: channel A must hold the constant pdf of kind {spec['kind']}")
    elif spec["kind"] == "cosine":        # pdf = cos / pi: A = z (integer) or z / pi
        z = np.maximum(comps[..., 2], 0)
        expected = z if bits else z / math.pi
        if np.abs(alpha - expected).max() > 2 * tol + step:
            raise Refused(f"{name}: channel A must hold the cosine pdf of each direction")
    elif alpha.min() < 0:
        raise Refused(f"{name}: channel A (the pdf) must not be negative")


def _uniform_coordinates(kind, spec, v):
    """(frames, n, k) coordinates of each frame's samples v (frames, n, C) that are
    uniform on [0, 1) where v is drawn as stbn.distributions draws the kind: a
    component; the height (1 - z, (1 - z) / 2, or 1 - z^2 for cosine weights) and the
    azimuth of a direction."""
    if kind == "vector":
        return v if spec["range"] == "unit" else (v + 1) / 2
    azimuth = np.mod(np.arctan2(v[..., 1], v[..., 0]) / (2 * np.pi), 1.0)[..., None]
    if v.shape[-1] == 2:
        return azimuth
    z = v[..., 2:3]
    height = {"unitvec": (1 - z) / 2, "hemisphere": 1 - z, "cosine": 1 - z * z}[kind]
    return np.concatenate([height, azimuth], axis=-1)


def _spread(spec, comps, name, tol):
    """Each frame holds a stratified draw of the kind's distribution, only permuted
    (stbn.distributions): each of its uniform coordinates must be within a
    Kolmogorov-Smirnov distance of 2 / sqrt(n) plus the file's precision of the uniform
    law (honest draws stay below 1.1 / sqrt(n): 12 seeds of each kind, n = 4 .. 16384),
    and unitvec dim 1 must hold +1 in half of each frame as nearly. A constant or
    biased field is far off. Envmap: its image gives the law, not checked here."""
    kind = spec["kind"]
    if kind == "envmap":
        return
    frames, n = comps.shape[0], comps.shape[1] * comps.shape[2]
    v = comps.reshape(frames, n, -1)
    if v.shape[-1] == 1 and kind == "unitvec":
        off = np.abs((v[..., 0] > 0).mean(axis=1) - 0.5)
    else:
        s = np.sort(_uniform_coordinates(kind, spec, v), axis=1)
        i = np.arange(n)[None, :, None]
        off = np.maximum((i + 1) / n - s, s - i / n).max(axis=(1, 2))
    limit = 2 / math.sqrt(n) + 4 * tol
    bad = np.flatnonzero(off > limit)
    if bad.size:
        where = f"frame {bad[0]}" if frames > 1 else "the frame"
        raise Refused(f"{name}: {where} is not distributed as kind {kind} draws it (Kolmogorov-Smirnov "
                      f"distance {off[bad[0]]:.3g} from its law, at most {limit:.3g})")


def same_as_local(spec, key, listed):
    """Raise Refused unless a local generation of spec has the files listed
    ({name: sha256}), byte for byte. Specs whose bytes depend on the machine's speed
    (time_budget > 0) are not compared."""
    if spec.get("time_budget"):
        return
    from stbn.generate import generate
    from stbn.spec import normalize
    with tempfile.TemporaryDirectory(prefix="stbn-verify-") as tmp:
        record = generate(normalize(spec), key, pathlib.Path(tmp) / key)
    for entry in record["files"]:
        if listed.get(entry["name"]) != entry["sha256"]:
            raise Refused(f"{entry['name']}: differs from this server's own generation of the "
                          "spec (--verify-uploads)")
