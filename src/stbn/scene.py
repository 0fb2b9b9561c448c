"""Scenes: one manifest for every mask a renderer samples, planned down to what it uses.

A manifest (TOML, or the same structure as JSON) lists the scene's passes. plan()
turns it into mask specs (ordinary stbn.spec specs, so each mask has its own cache key
and is shared with every other scene and with plain mask requests) and textures
(which mask goes into which channel, format and file). build() writes the textures
and scene.json atomically. The rules (all documented in MANIFEST_HELP and the README):

- depth: the frames the pass's temporal filter looks at, rounded up to a power of two
  (so `frame & (depth - 1)` indexes it): ema:ALPHA -> the last frames holding 95% of
  its weight (ceil(ln 0.05 / ln(1 - ALPHA)); ema:0.1 -> 29 -> 32), box:N -> N,
  gauss:SIGMA -> its 2 round(4 SIGMA) + 1 taps; none (a still) -> 1; at most max_depth.
- channels: only the components the sampling has (scalar 1, vectorN N, unitvec2 2,
  unitvec3 / hemisphere / cosine / envmap 3); pdfs are not stored (they are constants
  or z / pi), except envmap's, which varies per texel: it gets an R32F texture of its
  own (layer = frame, the same offset), the density per steradian of the stored
  direction, so a sample weighs f(dir) L(dir) / pdf. The direction's texture keeps
  `bits`; the pdf keeps 24 bits and half's range (65504) would not hold a sharp sun.
- bits: the smallest format keeping the bits the pass consumes: unorm 8 or 16 bits,
  float R16F (11 bits) or R32F (24 bits); a scalar frame of N pixels has only N values,
  so it never needs more than ceil(log2 N) bits.
- spp > 1: sample s uses its own mask (seed + s), independent of the others; or, with
  spp_axis = "w" (scalar), all samples are one 4-D mask W x H x depth x spp whose 4th
  axis is the sample (energy grouping `axes`, 2x1x1 or 2x2): blue across samples as
  well. Its texture holds depth x spp layers, sample-major: sample s, frame f is layer
  s * depth + (f mod depth) (scene.json gives each sample its first_layer).
- identical masks (same spec) are stored once; each further pass that reads one gets a
  different spatial offset (R2 sequence) so its noise is not the same as the first's.
- masks of the same tile, depth and storage share textures: a 3-channel mask takes a
  scalar into its 4th channel, 2-channel masks pair up (taking up to two scalars),
  scalars go four to a texture; only a lone 3-channel mask in KTX2/DDS is padded.
"""
import json
import math
import os
import pathlib
import re
import sys

from stbn import ENGINE_VERSION, filters
from stbn import spec as specs
from stbn.kinds import MAX_SECONDS, TIMES

if sys.version_info >= (3, 11):
    import tomllib
else:                                     # the same parser, before it joined the library
    import tomli as tomllib

LAYOUTS = ("ktx2", "dds", "stack-png", "slices")
# sampling -> (spec fields, component names, components stored as c * 0.5 + 0.5 in unorm)
SAMPLINGS = {
    "scalar": ({"kind": "scalar"}, ("value",), False),
    "vector2": ({"kind": "vector", "dim": 2}, ("x", "y"), None),
    "vector3": ({"kind": "vector", "dim": 3}, ("x", "y", "z"), None),
    "vector4": ({"kind": "vector", "dim": 4}, ("x", "y", "z", "w"), None),
    "unitvec2": ({"kind": "unitvec", "dim": 2}, ("x", "y"), True),
    "unitvec3": ({"kind": "unitvec", "dim": 3}, ("x", "y", "z"), True),
    "hemisphere": ({"kind": "hemisphere"}, ("x", "y", "z"), True),
    "cosine": ({"kind": "cosine"}, ("x", "y", "z"), True),
    "envmap": ({"kind": "envmap"}, ("x", "y", "z"), True),
}
ENVMAP_DIRECTIONS = ("z up: theta from +z, phi from +x towards +y; the image's row 0 is +z, "
                     "its column 0 phi = 0 (u = phi / 2 pi)")
PDF = {"unitvec2": "1 / (2 pi) per radian", "unitvec3": "1 / (4 pi) per steradian",
       "hemisphere": "1 / (2 pi) per steradian", "cosine": "z / pi per steradian"}
MAX_TILE = 4096
# Swap steps of a filter-adapted vector member instead of the kind's 4000: at a 64x64x32
# tile 4000 steps of the filter loss take about 4 min a mask on 2 cores (bench/scene.py);
# bench/filters.py: 256 steps leave 0.75x (unitvec3) / 0.80x (cosine) of today's error.
FILTERED_VECTOR_STEPS = 256
MAX_PASSES = 64
MAX_SPP = 16
MAX_DEPTH = 1024
MAX_TEXT = 64
MAX_IMAGE_NAME = 1024
MAX_SCENE_VOXELS = 1 << 26          # all masks of one scene together
MAX_MANIFEST_BYTES = 1 << 20
WINDOW_SHARE = 0.95
NAME = re.compile(r"[A-Za-z0-9_-]{1,48}")
R2 = (0.7548776662466927, 0.5698402909980532)   # plastic-number sequence: well spread offsets

# (field, default, meaning): the manifest's whole vocabulary, shown by --help.
TOP_FIELDS = [
    ("tile", [64, 64], f"[W, H] of every mask, each in [1, {MAX_TILE}]"),
    ("layout", "ktx2", "ktx2 (2-D array textures), dds (DX10 texture arrays), stack-png "
                       "(frames stacked vertically), slices (one PNG per frame)"),
    ("seed", 0, "base seed; sample s of a pass uses seed + s"),
    ("max_depth", 64, f"most frames any mask gets, in [1, {MAX_DEPTH}]"),
    ("pass", None, f"the passes: a list of 1 to {MAX_PASSES} tables ([[pass]] in TOML)"),
]
PASS_FIELDS = [
    ("name", None, "required: the pass's name, 1-48 of A-Z a-z 0-9 _ -, unique"),
    ("sampling", None, "required: " + ", ".join(SAMPLINGS)),
    ("spp", 1, f"samples per pixel per frame, in [1, {MAX_SPP}]; each has its own mask "
               "(or see spp_axis)"),
    ("bits", 8, "bits of each value the pass consumes, in [1, 16] (unorm) or [1, 24] (float)"),
    ("encoding", "unorm", "unorm (8/16-bit integers) or float (R16F/R32F; 1-channel "
                          "samplings, ktx2 and dds only)"),
    ("range", "unit", "vector2..4 only: unit [0, 1)^N or signed [-1, 1]^N"),
    ("filter_xy", "none", "the pass's spatial denoiser: gauss:SIGMA, box:N, binomial:N, none"),
    ("filter_z", "none", "its temporal accumulation: ema:ALPHA, box:N, gauss:SIGMA, none "
                         "(a still); sets the depth"),
    ("combine", "product", "how the two filters' losses combine: product or separate:W"),
    ("tile", None, "[W, H] for this pass instead of the scene's"),
    ("depth", None, "frames for this pass instead of the filter_z rule, in [1, max_depth]"),
    ("time", "blue", "scalar only: blue, or stratified (each pixel's frames fall one in each "
                     "of depth strata of [0, 1); depth must divide W*H)"),
    ("spp_axis", "none", "none: each sample its own mask; w (scalar, spp > 1, no filters): "
                         "the samples are the 4th axis W of one 4-D mask W x H x depth x spp, "
                         "layer = sample * depth + frame"),
    ("axes", "2x1x1", "with spp_axis = \"w\": the 4-D energy, 2x1x1 (XY, frames, samples each "
                      "their own Gaussian) or 2x2 (XY and the frames x samples plane)"),
    ("sigma_w", None, "with spp_axis = \"w\": the energy's sigma across samples, in [0.7, 6] "
                      "(default: sigma_z, 1.9)"),
    ("image", None, "envmap only, and required there: the lat-long EXR/HDR env map to "
                    "importance-sample; `stbn scene build`/`plan`: a path relative to the "
                    "manifest's folder; the service: a name in its --image-dir. Its pdf is "
                    "stored as R32F (layouts ktx2, dds)"),
]


class SceneError(specs.SpecError):
    """A bad manifest; str() is one line naming the pass and the field."""


def _show(value):
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _int(where, field, value, lo, hi):
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise SceneError(where + field, f"must be an integer in [{lo}, {hi}], got {_show(value)}")
    return value


def _text(where, field, value, allowed=None):
    if not isinstance(value, str) or len(value) > MAX_TEXT or "\0" in value:
        raise SceneError(where + field, f"must be a text of at most {MAX_TEXT} characters "
                                        f"without NUL, got {_show(value)}")
    if allowed is not None and value not in allowed:
        raise SceneError(where + field, f"must be one of {', '.join(allowed)}, got {_show(value)}")
    return value


def _tile(where, value):
    if not isinstance(value, list) or len(value) != 2:
        raise SceneError(where + "tile", f"must be [W, H], got {_show(value)}")
    return [_int(where, "tile", v, 1, MAX_TILE) for v in value]


def _unknown(where, raw, fields):
    names = [f[0] for f in fields]
    extra = [k for k in raw if k not in names]
    if extra:
        k = str(extra[0])
        raise SceneError(where + (k if NAME.fullmatch(k) else _show(k)),
                         f"unknown field (allowed: {', '.join(names)})")


def load(path):
    """The manifest of a .toml or .json file as a dict; SceneError if unreadable."""
    path = pathlib.Path(path)
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_MANIFEST_BYTES + 1)
    except OSError as e:
        raise SceneError("manifest", f"cannot read {path}: {e.strerror}") from None
    return loads(data, "json" if path.suffix.lower() == ".json" else "toml")


def loads(data, syntax):
    if len(data) > MAX_MANIFEST_BYTES:
        raise SceneError("manifest", f"must be at most {MAX_MANIFEST_BYTES} bytes")
    if b"\0" in data:
        raise SceneError("manifest", "contains a NUL byte")
    try:
        text = data.decode("utf-8")
        return json.loads(text) if syntax == "json" else tomllib.loads(text)
    except UnicodeDecodeError:
        raise SceneError("manifest", "is not UTF-8 text") from None
    except (ValueError, RecursionError) as e:   # TOMLDecodeError and JSONDecodeError are ValueErrors
        raise SceneError("manifest", f"not valid {syntax.upper()}: {str(e).splitlines()[0]}") from None


def parse(raw):
    """The checked manifest: every field present (defaults filled), passes as dicts."""
    if not isinstance(raw, dict):
        raise SceneError("manifest", "must be a table (a JSON object)")
    _unknown("", raw, TOP_FIELDS)
    scene = {"tile": _tile("", raw.get("tile", [64, 64])),
             "layout": _text("", "layout", raw.get("layout", "ktx2"), LAYOUTS),
             "seed": _int("", "seed", raw.get("seed", 0), 0, 2**63 - 1 - MAX_SPP),
             "max_depth": _int("", "max_depth", raw.get("max_depth", 64), 1, MAX_DEPTH)}
    passes = raw.get("pass")
    if not isinstance(passes, list) or not 1 <= len(passes) <= MAX_PASSES:
        raise SceneError("pass", f"must be a list of 1 to {MAX_PASSES} passes ([[pass]] tables), "
                                 f"got {_show(passes)}")
    scene["passes"], seen = [], set()
    for i, p in enumerate(passes, 1):
        where = f"pass {i}: "
        if not isinstance(p, dict):
            raise SceneError(f"pass {i}", f"must be a table, got {_show(p)}")
        if "name" not in p or not isinstance(p["name"], str) or not NAME.fullmatch(p["name"]):
            raise SceneError(where + "name", f"required, 1-48 of A-Z a-z 0-9 _ -, got {_show(p.get('name'))}")
        where = f"pass {p['name']}: "
        if p["name"] in seen:
            raise SceneError(where + "name", "used by an earlier pass; names must be unique")
        seen.add(p["name"])
        scene["passes"].append(_pass(where, p, scene))
    return scene


def _pass(where, p, scene):
    _unknown(where, p, PASS_FIELDS)
    if "sampling" not in p:
        raise SceneError(where + "sampling", f"required: one of {', '.join(SAMPLINGS)}")
    out = {"name": p["name"], "sampling": _text(where, "sampling", p["sampling"], tuple(SAMPLINGS)),
           "spp": _int(where, "spp", p.get("spp", 1), 1, MAX_SPP),
           "encoding": _text(where, "encoding", p.get("encoding", "unorm"), ("unorm", "float"))}
    top = 16 if out["encoding"] == "unorm" else 24
    bits = p.get("bits", 8)
    if out["encoding"] == "unorm" and isinstance(bits, int) and not isinstance(bits, bool) and 16 < bits <= 24:
        raise SceneError(where + "bits", f"unorm keeps at most 16 bits, got {bits}; "
                                         "encoding = \"float\" keeps up to 24 (R32F)")
    out["bits"] = _int(where, "bits", bits, 1, top)
    vector = SAMPLINGS[out["sampling"]][0]["kind"] == "vector"
    if "range" in p and not vector:
        raise SceneError(where + "range", "applies only to vector2, vector3 and vector4 sampling")
    out["range"] = _text(where, "range", p.get("range", "unit"), ("unit", "signed")) if vector else None
    if "time" in p and out["sampling"] != "scalar":
        raise SceneError(where + "time", f"applies only to scalar sampling, got {out['sampling']}")
    out["time"] = _text(where, "time", p.get("time", "blue"), TIMES)
    _fourth_axis(where, p, out)
    out["image"] = _image_name(where, p, out["sampling"], scene["layout"])
    for name in ("filter_xy", "filter_z", "combine"):
        out[name] = _text(where, name, p.get(name, "none" if name != "combine" else "product"))
    out["tile"] = _tile(where, p["tile"]) if "tile" in p else scene["tile"]
    out["depth"] = _int(where, "depth", p["depth"], 1, scene["max_depth"]) if "depth" in p else None
    channels = len(SAMPLINGS[out["sampling"]][1])
    if out["encoding"] == "float":
        if channels > 1:
            raise SceneError(where + "encoding", f"float textures (R16F, R32F) have one channel; "
                                                 f"{out['sampling']} has {channels}")
        if scene["layout"] not in ("ktx2", "dds"):
            raise SceneError(where + "encoding", f"float needs layout ktx2 or dds (PNG holds "
                                                 f"8/16-bit integers), got layout {scene['layout']}")
    return out


def _fourth_axis(where, p, out):
    """spp_axis, axes, sigma_w: a 4-D member, or an error naming what rules it out."""
    from stbn.kernels.taps import AXES
    out["spp_axis"] = _text(where, "spp_axis", p.get("spp_axis", "none"), ("none", "w"))
    four = out["spp_axis"] == "w"
    for name in ("axes", "sigma_w"):
        if name in p and not four:
            raise SceneError(where + name, 'applies only with spp_axis = "w" (a 4-D mask)')
    out["axes"] = _text(where, "axes", p.get("axes", "2x1x1"), AXES) if four else None
    if "sigma_w" in p and p["sigma_w"] is None:            # JSON null is not "the default"
        raise SceneError(where + "sigma_w", "must be a number, got None")
    out["sigma_w"] = p.get("sigma_w") if four else None    # its range: the member spec's
    if not four:
        return
    if out["sampling"] != "scalar":
        raise SceneError(where + "spp_axis", f"a 4-D mask (samples along W) is scalar only, "
                                             f"got {out['sampling']}")
    if out["spp"] == 1:
        raise SceneError(where + "spp_axis", 'w makes sample s the W index s: needs spp > 1, got spp 1')
    if out["time"] == "stratified":
        raise SceneError(where + "time", 'stratified masks are 3-D; spp_axis = "w" makes a 4-D '
                                         'one (use one of the two)')
    for name in ("filter_xy", "filter_z"):
        if p.get(name, "none") != "none":
            raise SceneError(where + name, 'filter-adapted masks are 3-D; with spp_axis = "w" '
                                           '(a 4-D mask) set filter_xy and filter_z to none and '
                                           'the frames with depth')


def _image_name(where, p, sampling, layout):
    """The pass's image name as written (read later, by plan()'s image_spec)."""
    if sampling != "envmap":
        if "image" in p:
            raise SceneError(where + "image", f"applies only to envmap sampling, got {sampling}")
        return None
    if "image" not in p:
        raise SceneError(where + "image", "required for envmap sampling: the lat-long EXR or HDR "
                                          "env map to importance-sample")
    name = p["image"]
    if not isinstance(name, str) or not name or len(name) > MAX_IMAGE_NAME or "\0" in name:
        raise SceneError(where + "image", f"must be a lat-long EXR or HDR file name of 1 to "
                                          f"{MAX_IMAGE_NAME} characters without NUL, got {_show(name)}")
    if layout not in ("ktx2", "dds"):
        raise SceneError(where + "sampling", f"envmap stores its pdf as R32F floats, which need "
                                             f"layout ktx2 or dds, got layout {layout}")
    return name


def local_images(folder):
    """plan()'s image_spec for a manifest in folder: images are paths relative to it
    (made absolute, so the spec reads the same file from any working folder)."""
    def image_spec(raw):
        return specs.normalize({**raw, "image": os.path.realpath(os.path.join(folder, raw["image"]))})
    return image_spec


def depth_rule(text, max_depth):
    """(frames, why) for a temporal filter text (already checked)."""
    f = filters.parse_z(text)
    if f.is_none:
        return 1, "no temporal filter (a still image): 1 frame"
    if f.name == "ema":
        a = f.param
        # log1p: 1 - a rounds to 1 below ALPHA ~1e-16; an ALPHA that small looks past
        # any max_depth (the window is capped before it could overflow math.ceil).
        frames = math.log(1 - WINDOW_SHARE) / math.log1p(-a) if a < 1 else 1
        window = max(1, math.ceil(min(frames, 2 * MAX_DEPTH) - 1e-9))
        last = f"more than {MAX_DEPTH} frames" if frames > MAX_DEPTH else f"the last {window} frame(s)"
        why = f"{f} puts {WINDOW_SHARE:.0%} of its weight on {last}"
    else:
        window = len(f.taps())
        why = f"{f} sees {window} frame(s)"
    depth = 1 << (window - 1).bit_length()
    why += f" -> {depth} (a power of two: frame & (depth - 1) indexes it)" if depth != window else f" -> {depth}"
    if depth > max_depth:
        depth, why = max_depth, why + f", capped at max_depth {max_depth}"
    return depth, why


def _storage(p, size):
    """(storage, bits kept, why) of a pass's values at tile size."""
    bits, why = p["bits"], f"{p['bits']} bit(s) consumed"
    if p["sampling"] == "scalar":
        levels = size[0] * size[1]
        need = max(1, (levels - 1).bit_length())
        if need < bits:
            bits, why = need, why + f", but a {size[0]}x{size[1]} frame has only {levels} values ({need} bits)"
    if p["encoding"] == "float":
        storage = "half" if bits <= 11 else "float"
    else:
        storage = "unorm8" if bits <= 8 else "unorm16"
    return storage, bits, why + f" -> {storage}"


RANK = {"unorm8": 0, "unorm16": 1, "half": 2, "float": 3}
BYTES = {"unorm8": 1, "unorm16": 2, "half": 2, "float": 4}


def _adapted_vector(p):
    return p["sampling"] != "scalar" and (p["filter_xy"], p["filter_z"]) != ("none", "none")


def _member_spec(where, p, size, depth, seed, image_spec):
    raw = {**SAMPLINGS[p["sampling"]][0], "size": [size[0], size[1], depth], "seed": seed,
           "format": "npy", "filter_xy": p["filter_xy"], "filter_z": p["filter_z"],
           "combine": p["combine"]}
    if p["spp_axis"] == "w":
        raw.update(size=raw["size"] + [p["spp"]], axes=p["axes"])
        if p["sigma_w"] is not None:
            raw["sigma_w"] = p["sigma_w"]
    if p["range"] is not None:
        raw["range"] = p["range"]
    if p["time"] != "blue":
        raw["time"] = p["time"]
    if p["image"] is not None:   # npy keeps no pdf: one EXR whose A is the raw pdf
        raw.update(image=p["image"], format="exr-float", layout="stack")
    if _adapted_vector(p):
        raw["iterations"] = FILTERED_VECTOR_STEPS
    try:
        return image_spec(raw) if p["image"] is not None else specs.normalize(raw)
    except SceneError:
        raise
    except specs.SpecError as e:
        if hasattr(e, "minutes"):      # the work bound: a manifest has no iterations field
            remedy = ", or set filter_xy and filter_z to none" if _adapted_vector(p) else ""
            raise SceneError(where + "tile", f"a {raw['kind']} mask of {size[0]}x{size[1]}x{depth} "
                             f"would take about {e.minutes} min on a 2-core CPU (at most "
                             f"{MAX_SECONDS // 60} min): lower tile or depth{remedy}") from None
        raise SceneError(where + e.field, str(e).split(": ", 1)[1]) from None


def plan(scene, image_spec=None):
    """The plan of a parsed manifest: masks, textures, passes and notes (a JSON-able dict).

    image_spec(raw spec) -> spec normalises the members that read an image (envmap):
    local_images(folder) for a manifest file, the service's own for POST /scenes; by
    default images are paths relative to the current folder."""
    image_spec = image_spec or specs.normalize
    slots, masks, passes, notes = {}, {}, [], []
    for p in scene["passes"]:
        where = f"pass {p['name']}: "
        w, h = p["tile"]
        if p["depth"] is not None:
            depth, depth_why = p["depth"], f"set by the pass (depth = {p['depth']})"
        else:
            try:
                depth, depth_why = depth_rule(p["filter_z"], scene["max_depth"])
            except filters.FilterError as e:
                raise SceneError(where + "filter_z", str(e)) from None
        storage, bits, bits_why = _storage(p, (w, h))
        names = SAMPLINGS[p["sampling"]][1]
        signed = SAMPLINGS[p["sampling"]][2] if p["range"] is None else p["range"] == "signed"
        four = p["spp_axis"] == "w"
        layers = depth * p["spp"] if four else depth
        entry = {"name": p["name"], "sampling": p["sampling"], "spp": p["spp"], "size": [w, h],
                 "depth": depth, "layers": layers, "spp_axis": p["spp_axis"],
                 "bits": bits, "storage": storage, "samples": [],
                 "why": {"size": f"{w}x{h}: " + ("the pass's tile" if p["tile"] is not scene["tile"]
                                                 else "the scene's tile"),
                         "depth": depth_why, "bits": bits_why,
                         "channels": f"{len(names)} ({', '.join(names)}): the components of "
                                     f"{p['sampling']}" + (f"; pdf = {PDF[p['sampling']]} is not stored"
                                                           if p["sampling"] in PDF else "")
                                     + ("; its pdf per steradian in an R32F texture of its own"
                                        if p["image"] is not None else "")},
                 "components": _components(p["sampling"], names), "signed": signed,
                 "range": p["range"], **({"image": p["image"]} if p["image"] is not None else {})}
        if four:
            entry["why"]["samples"] = (f"{p['spp']} samples: the W axis of one 4-D mask "
                                       f"{w}x{h}x{depth}x{p['spp']} (axes {p['axes']}), "
                                       f"{layers} layers, sample s from layer s * {depth}")
        for s in range(1 if four else p["spp"]):
            spec = _member_spec(where, p, (w, h), depth, scene["seed"] + s, image_spec)
            key = specs.spec_key(spec)
            label = p["name"] if p["spp"] == 1 or four else f"{p['name']}_s{s}"
            pdf = ["pdf"] if p["image"] is not None else []
            mask = masks.setdefault(key, {"key": key, "spec": spec, "sampling": p["sampling"],
                                          "components": list(names) + pdf, "signed": signed,
                                          "readers": []})
            k = len(mask["readers"])
            offset = [int((k * R2[0]) % 1.0 * w), int((k * R2[1]) % 1.0 * h)]
            mask["readers"].append(label)
            slot_id = (key, p["encoding"])
            slot = slots.setdefault(slot_id, {"id": slot_id, "key": key, "label": label,
                                              "storage": storage, "components": names,
                                              "size": [w, h], "depth": layers})
            if RANK[storage] > RANK[slot["storage"]]:
                slot["storage"] = storage
            entry["samples"] += [{"key": key, "seed": scene["seed"] + s, "offset": offset,
                                  "slot": slot_id, "first_layer": i * depth}
                                 for i in (range(p["spp"]) if four else [0])]
            if pdf:
                slots.setdefault((key, "pdf"), {"id": (key, "pdf"), "key": key, "label": label,
                                                "storage": "float", "components": ("pdf",),
                                                "size": [w, h], "depth": depth})
                entry["samples"][-1]["pdf_slot"] = (key, "pdf")
            if k:
                notes.append(f"pass {label} reads the mask of {mask['readers'][0]} (same spec) "
                             f"at offset ({offset[0]}, {offset[1]}) instead of storing a copy"
                             + (" (a 1x1 tile has no other offset: the same values)" if w == h == 1 else ""))
        if four:
            notes.append(f"pass {p['name']}: its {p['spp']} samples are the W axis of one 4-D mask "
                         f"(axes {p['axes']}, seed {scene['seed']}): blue across samples too")
        elif p["spp"] > 1:
            notes.append(f"pass {p['name']}: its {p['spp']} samples use {p['spp']} independent masks "
                         f"(seeds {scene['seed']}..{scene['seed'] + p['spp'] - 1}), not copies")
        if _adapted_vector(p):
            notes.append(f"pass {p['name']}: filter-adapted {spec['kind']} mask with "
                         f"{FILTERED_VECTOR_STEPS} swap steps (the kind's default 4000 takes minutes "
                         "a mask under the filter loss)")
        if p["sampling"] in PDF:
            notes.append(f"pass {p['name']}: pdf channel left out ({PDF[p['sampling']]})")
        if p["image"] is not None:
            notes.append(f"pass {p['name']}: pdf kept (it varies with the env map), as R32F "
                         "in a texture of its own")
        passes.append(entry)
    textures = _pack(list(slots.values()), scene["layout"])
    where_is = {}
    for t in textures:
        for c, (slot, _) in enumerate(t["channels_of"]):
            if slot is not None:
                where_is.setdefault(slot["id"], []).append((t, c))
    for entry in passes:
        for sample in entry["samples"]:
            hits = where_is[sample.pop("slot")]
            tex = hits[0][0]
            sample.update(texture=tex["name"], format=tex["format"],
                          channels="".join("rgba"[c] for _, c in hits),
                          encoding=_encoding(tex["storage"], entry["signed"]))
            if "pdf_slot" in sample:
                (tex, c), = where_is[sample.pop("pdf_slot")]
                sample["pdf"] = {"texture": tex["name"], "format": tex["format"], "channels": "rgba"[c],
                                 "encoding": _encoding(tex["storage"], False)}
        stored = {t["storage"] for t in textures for s in entry["samples"] if t["name"] == s["texture"]}
        if stored != {entry["storage"]}:
            entry["why"]["bits"] += f"; stored as {'/'.join(sorted(stored))} (shared with a pass needing more)"
    for t in textures:
        if t["padding"]:
            notes.append(f"texture {t['name']}: {t['padding']} channel(s) of zeros ({t['format']}: "
                         "the formats have no 3-channel variant)")
        t["channels"] = [None if s is None else {"mask": s["key"], "component": comp, "label": s["label"]}
                         for s, comp in t.pop("channels_of")]
    members = [{"key": m["key"], "spec": m["spec"], "sampling": m["sampling"],
                "components": m["components"], "signed": m["signed"], "readers": m["readers"]}
               for m in masks.values()]
    total = sum(math.prod(m["spec"]["size"]) for m in members)
    if total > MAX_SCENE_VOXELS:
        raise SceneError("tile", f"the scene's masks hold {total} values; at most {MAX_SCENE_VOXELS}")
    return {"engine_version": ENGINE_VERSION, "layout": scene["layout"], "tile": scene["tile"],
            "seed": scene["seed"], "members": members, "textures": textures, "passes": passes,
            "notes": notes, "bytes": sum(t["bytes"] for t in textures)}


def _components(sampling, names):
    """[{name, meaning}] in channel order: the i-th is a sample's channels[i]."""
    if sampling == "scalar":
        return [{"name": "value", "meaning": "threshold in [0, 1): its rank in the frame / "
                                             "pixels (each frame an exact permutation)"}]
    if sampling == "envmap":
        return [{"name": n, "meaning": f"component {n} of the unit direction ({ENVMAP_DIRECTIONS})"}
                for n in names] + [
            {"name": "pdf", "meaning": "the direction's density per steradian (the env map's "
                                       "luminance / its integral over the sphere): weigh the "
                                       "sample by 1 / pdf"}]
    return [{"name": n, "meaning": f"component {n}" + (f" (pdf = {PDF[sampling]})"
                                                       if n == "z" and sampling == "cosine" else "")}
            for n in names]


def _encoding(storage, signed):
    """How a stored component decodes."""
    if storage == "half":
        return "the value as a half float, rounded down to its precision (below 1)"
    if storage == "float":
        return "the value as a float"
    b = 8 if storage == "unorm8" else 16
    return (f"unorm{b}: q = min(floor(c * {1 << b}), {(1 << b) - 1}); a UNORM fetch reads "
            f"q / {(1 << b) - 1}; (q + 0.5) / {1 << b} is the centre of its interval"
            + ("; c = component * 0.5 + 0.5, so component = 2 c - 1" if signed else "; c = the value"))


def _pack(slots, layout):
    """Textures of slots: same tile, depth and storage may share one texture (see the
    module docstring); floats stay alone (R16F/R32F have one channel)."""
    from stbn.textures import FORMATS, format_for
    groups = {}
    for s in slots:
        groups.setdefault((tuple(s["size"]), s["depth"], s["storage"]), []).append(s)
    bins = []
    for (_, _, storage), group in groups.items():
        if storage in ("half", "float"):
            bins += [[s] for s in group]
            continue
        by = {c: [s for s in group if len(s["components"]) == c] for c in (1, 2, 3, 4)}
        ones = by[1]
        bins += [[s] for s in by[4]]
        for s in by[3]:
            bins.append([s] + ([ones.pop(0)] if ones else []))
        twos = by[2]
        while len(twos) >= 2:
            bins.append([twos.pop(0), twos.pop(0)])
        if twos:
            bins.append(twos + [ones.pop(0) for _ in range(2)] if len(ones) >= 2 else twos)
        while ones:
            take = 4 if len(ones) >= 4 else 2 if len(ones) >= 2 else 1
            bins.append([ones.pop(0) for _ in range(take)])
    textures = []
    for i, b in enumerate(bins):
        storage, used = b[0]["storage"], sum(len(s["components"]) for s in b)
        if layout in ("stack-png", "slices"):        # PNG has 1..4 channels: no padding
            fmt, width = f"PNG {8 if storage == 'unorm8' else 16}-bit x{used}", used
        else:
            fmt = format_for(used, storage)
            width = FORMATS[fmt][2]
        channels_of = [(s, comp) for s in b for comp in s["components"]] + [(None, None)] * (width - used)
        w, h = b[0]["size"]
        # labels joined by "-": no "+" or other character that a shell or URL treats apart
        textures.append({"name": f"tex{i}_" + "-".join(s["label"] for s in b), "format": fmt,
                         "storage": storage, "size": [w, h], "layers": b[0]["depth"],
                         "bytes": w * h * b[0]["depth"] * width * BYTES[storage],
                         "padding": width - used, "channels_of": channels_of})
    return textures
