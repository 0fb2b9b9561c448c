"""A scene plan as text (`stbn scene plan`), and as files: textures plus scene.json.

build() takes the plan (a dict, from stbn.scene.plan or from the service) and a function
giving each member mask's values, so the local build and the service client write the
same files from the same masks.
"""
import hashlib
import json
import pathlib
import re
import shutil

import numpy as np

from stbn import masks, shaders, textures

RECORD = "scene.json"
SAFE_NAME = re.compile(r"tex[0-9]+_[A-Za-z0-9_+-]{1,240}")   # "+": names of older servers' plans
KEY = re.compile(r"[0-9a-f]{64}")


def index_rule(layout, size, depth, four=False):
    """How an engine finds a texel; four: samples along W of a 4-D mask, where sample
    s starts at its first_layer (s * depth)."""
    w, h = size
    layer = f"first_layer + frame mod {depth}" if four else f"frame mod {depth}"
    if layout == "stack-png":
        return (f"texel(x, y, frame{', sample' if four else ''}) = image[row = ({layer}) * {h} + "
                f"(y + offset.y) mod {h}][column = (x + offset.x) mod {w}]")
    where = "layer" if layout in ("ktx2", "dds") else "file _NNNN"
    if four:
        return (f"texel(pixel, frame, sample) = mask[(pixel + offset) mod ({w}, {h})][{layer}] "
                f"({where} = {layer}; first_layer = sample * {depth})")
    return (f"texel(pixel, frame) = mask[(pixel + offset) mod ({w}, {h})][frame mod {depth}] "
            f"({where} = frame mod {depth})")


def describe(plan):
    """The plan as lines of text: masks, textures, passes, what was left out or shared."""
    layout = plan["layout"]
    out = [f"scene: {len(plan['passes'])} pass(es) -> {len(plan['members'])} mask(s) in "
           f"{len(plan['textures'])} texture(s), {plan['bytes']} bytes, layout {layout}"
           + (" (raw texel bytes; PNG files are compressed)" if "png" in layout or layout == "slices" else "")]
    out.append("masks:")
    for m in plan["members"]:
        s = m["spec"]
        size = "x".join(map(str, s["size"]))
        filt = "" if s["filter_xy"] == s["filter_z"] == "none" else f" filters {s['filter_xy']} / {s['filter_z']}"
        if filt and s.get("iterations"):
            filt += f", {s['iterations']} swap steps"
        stored = sum(t["bytes"] // len(t["channels"]) for t in plan["textures"]
                     for c in t["channels"] if c and c["mask"] == m["key"])
        out.append(f"  {m['key'][:12]}  {s['kind']} {size} seed {s['seed']}{filt}, {stored} bytes, "
                   f"read by {', '.join(m['readers'])}")
    out.append("textures:")
    for t in plan["textures"]:
        chans = ", ".join("0 (padding)" if c is None else f"{c['label']}.{c['component']}"
                          for c in t["channels"])
        out.append(f"  {t['name']}: {t['format']} {t['size'][0]}x{t['size'][1]}, {t['layers']} layer(s), "
                   f"{t['bytes']} bytes; {'rgba'[:len(t['channels'])]} = {chans}")
    out.append("passes:")
    for p in plan["passes"]:
        out.append(f"  {p['name']} ({p['sampling']}, spp {p['spp']}): "
                   + "; ".join(f"{s['texture']}.{s['channels']}"
                               + (f" + pdf {s['pdf']['texture']}.{s['pdf']['channels']}" if "pdf" in s else "")
                               + f" offset ({s['offset'][0]}, {s['offset'][1]})"
                               + (f" layers {s['first_layer']}..{s['first_layer'] + p['depth'] - 1}"
                                  if p.get("spp_axis") == "w" else "") for s in p["samples"]))
        for k in ("size", "depth", "samples", "channels", "bits"):
            if k in p["why"]:
                out.append(f"      {k:<8} {p['why'][k]}")
    out.append("left out / shared:")
    out += [f"  - {n}" for n in plan["notes"]] or ["  - nothing"]
    return out


def _digest(path):
    data = pathlib.Path(path).read_bytes()
    return {"name": path.name, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def api_names(texture):
    """Vulkan and DXGI names of a plan texture's format (PNG: the format its texels
    upload as, 3 channels padded to 4)."""
    fmt = texture["format"]
    if fmt not in textures.FORMATS:
        fmt = textures.format_for(len(texture["channels"]), texture["storage"])
    vk, dxgi = textures.API_NAMES[fmt]
    return {"vk_format": vk, "dxgi_format": dxgi}


def record(plan, written):
    """scene.json: what an engine needs to bind and index every pass (written: texture
    name -> paths of its files)."""
    files = {name: [p.name for p in paths] for name, paths in written.items()}
    names = {t["name"]: api_names(t) for t in plan["textures"]}
    passes = []
    for p in plan["passes"]:
        four = p.get("spp_axis") == "w"
        passes.append({
            "name": p["name"], "sampling": p["sampling"], "spp": p["spp"], "size": p["size"],
            "frames": p["depth"], "layers": p.get("layers", p["depth"]),
            "spp_axis": p.get("spp_axis", "none"), "bits": p["bits"], "components": p["components"],
            "index": index_rule(plan["layout"], p["size"], p["depth"], four),
            "samples": [{"sample": i, "texture": s["texture"], "files": files[s["texture"]],
                         "format": s["format"], **names[s["texture"]],
                         "channels": s["channels"], "encoding": s["encoding"],
                         "offset": s["offset"], "first_layer": s.get("first_layer", 0),
                         "mask_key": s["key"],
                         **({"pdf": {**s["pdf"], **names[s["pdf"]["texture"]],
                                     "files": files[s["pdf"]["texture"]]}} if "pdf" in s else {})}
                        for i, s in enumerate(p["samples"])]})
    texs = [{"name": t["name"], "format": t["format"], **names[t["name"]], "size": t["size"], "layers": t["layers"],
             "channels": {"rgba"[i]: (None if c is None else f"{c['label']}.{c['component']}")
                          for i, c in enumerate(t["channels"])},
             "files": [_digest(f) for f in written[t["name"]]]} for t in plan["textures"]]
    return {"engine_version": plan["engine_version"], "layout": plan["layout"], "tile": plan["tile"],
            "seed": plan["seed"], "passes": passes, "textures": texs,
            "masks": [{"key": m["key"], "spec": m["spec"]} for m in plan["members"]],
            "notes": plan["notes"]}


def build(plan, out_dir, values_of):
    """Write every texture of the plan, its shader code (stbn.shaders) and scene.json
    into out_dir, atomically.

    values_of(member) -> float array (D, H, W, C) of the member's components. The plan
    may come from a server, so its names and keys are checked before any is a path."""
    for t in plan["textures"]:
        if not SAFE_NAME.fullmatch(str(t["name"])):
            raise ValueError(f"plan: refusing texture name {t['name']!r}")
    for m in plan["members"]:
        if not KEY.fullmatch(str(m["key"])):
            raise ValueError(f"plan: refusing mask key {m['key']!r}")
    code = shaders.sources(plan)            # checks the passes before any mask is made
    members = {m["key"]: m for m in plan["members"]}
    cache = {}
    staging = masks.staging_dir(out_dir)
    try:
        written = {}
        for t in plan["textures"]:
            used = [c for c in t["channels"] if c is not None]
            w, h = t["size"]
            values = np.empty((t["layers"], h, w, len(used)))
            for i, c in enumerate(used):
                m = members[c["mask"]]
                if m["key"] not in cache:
                    cache[m["key"]] = np.asarray(values_of(m), dtype=np.float64)
                v = cache[m["key"]][..., m["components"].index(c["component"])]
                if m["signed"] and t["storage"].startswith("unorm"):
                    v = v * 0.5 + 0.5
                elif not m["signed"]:       # in [0, 1): below 1 as R16F/R32F store it
                    v = masks.below_one(v, t["storage"])
                values[..., i] = v
            texels = textures.encode(values, t["storage"])
            names = textures.write(staging, t["name"], texels, t["format"], plan["layout"])
            written[t["name"]] = [staging / n for n in names]
        for name, text in code.items():
            (staging / name).write_text(text)
        masks.write_json(staging / RECORD, {**record(plan, written),
                                            "shaders": [_digest(staging / n) for n in code]})
        publish(staging, out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return json.loads((pathlib.Path(out_dir) / RECORD).read_text())


def publish(staging, out_dir):
    """masks.publish with scene.json as the record: the textures (and shader files) an
    old scene.json listed that the new scene lacks are removed, nothing else is touched."""
    masks.publish(staging, out_dir, RECORD,
                  lambda old: [f["name"] for t in old["textures"] for f in t["files"]]
                  + [f["name"] for f in old.get("shaders", [])])


def member_values(folder, member):
    """Values (D, H, W, C) of a member mask generated (or downloaded) into folder, in
    the order of member["components"]: its components, then its pdf if it keeps one."""
    from stbn.kinds import KINDS
    spec = member["spec"]
    if spec["format"] != "npy" and spec["format"] not in masks.EXTENSIONS:
        raise ValueError(f"plan: refusing mask format {spec['format']!r}")
    if spec["format"] == "npy":
        v = np.load(pathlib.Path(folder) / "mask.npy").astype(np.float64)
        if len(spec["size"]) == 4:          # scalar (T, D, H, W): layer t * D + z
            return v.reshape((-1,) + v.shape[2:])[..., None]
        return v[..., None] if v.ndim == 3 else v
    mask = masks.load_channels(pathlib.Path(folder) / f"mask.{masks.EXTENSIONS[spec['format']]}")
    kind = KINDS[spec["kind"]]
    v = kind.decode(spec, mask)
    return np.concatenate([v, kind.decode_pdf(spec, mask)[..., None]], axis=-1) if "pdf" in member["components"] else v
