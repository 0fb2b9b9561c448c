"""Shader code for a scene: stbn_scene.hlsl, stbn_scene.glsl and stbn_scene.wgsl.

Written from the plan (the data scene.json is written from): one binding per texture
and, per pass, its constants and one function of (pixel, frame[, sample_index]) that
picks the layer, applies the reader's offset and decodes the channels to the values
the pass asked for. Textures are read with texel fetches (no sampler, no filtering).
The plan may come from a server, so every name and number is checked before it
becomes code.
"""
import re

from stbn.scene import NAME, SAMPLINGS

FILES = {"hlsl": "stbn_scene.hlsl", "glsl": "stbn_scene.glsl", "wgsl": "stbn_scene.wgsl"}
HELPERS = ("stbn_texel", "stbn_unorm8", "stbn_unorm16")
UNIT = ("unitvec2", "unitvec3", "hemisphere", "cosine", "envmap")   # renormalised after decoding
CHANNELS = re.compile(r"[rgba]{1,4}")
TEXTURE = re.compile(r"[A-Za-z0-9_+-]{1,250}")
COMPONENT = re.compile(r"[a-z]{1,8}")

# Per language: type names, templates of declarations and functions, and the texel fetch
# of a 2-D array ("array") or of one 2-D texture holding the layers stacked ("stack").
LANG = {
    "hlsl": {"float": ["float", "float2", "float3", "float4"], "uint": "uint", "uint2": "uint2",
             "const": "static const {type} {name} = {value};",
             "array": "static const {type} {name}[{n}] = {{ {values} }};",
             "fn": "{ret} {name}({params})", "param": "{type} {name}", "let": "{type} {name} = {value};",
             "texture": {"array": "Texture2DArray<float4>", "stack": "Texture2D<float4>"},
             "declare": "{type} {name};",
             "load": {"array": "t.Load(int4(int2(xy), int(layer), 0))",
                      "stack": "t.Load(int3(int(xy.x), int(layer * tile.y + xy.y), 0))"}},
    "glsl": {"float": ["float", "vec2", "vec3", "vec4"], "uint": "uint", "uint2": "uvec2",
             "const": "const {type} {name} = {value};",
             "array": "const {type} {name}[{n}] = {type}[{n}]({values});",
             "fn": "{ret} {name}({params})", "param": "{type} {name}", "let": "{type} {name} = {value};",
             "texture": {"array": "sampler2DArray", "stack": "sampler2D"},
             "declare": "layout(binding = STBN_BINDING + {i}) uniform {type} {name};",
             "load": {"array": "texelFetch(t, ivec3(ivec2(xy), int(layer)), 0)",
                      "stack": "texelFetch(t, ivec2(int(xy.x), int(layer * tile.y + xy.y)), 0)"}},
    "wgsl": {"float": ["f32", "vec2<f32>", "vec3<f32>", "vec4<f32>"], "uint": "u32", "uint2": "vec2<u32>",
             "const": "const {name}: {type} = {value};",
             "array": "const {name} = array<{type}, {n}>({values});",
             "fn": "fn {name}({params}) -> {ret}", "param": "{name}: {type}", "let": "let {name} = {value};",
             "texture": {"array": "texture_2d_array<f32>", "stack": "texture_2d<f32>"},
             "declare": "@group(STBN_GROUP) @binding(STBN_BINDING + {i}u) var {name}: {type};",
             "load": {"array": "textureLoad(t, vec2<i32>(xy), i32(layer), 0)",
                      "stack": "textureLoad(t, vec2<i32>(i32(xy.x), i32(layer * tile.y + xy.y)), 0)"}},
}
PNG_CHANNELS = ["PNG channels: grey is r; grey + alpha is r, g (upload it as RG: an importer",
                "that expands it to RGBA puts the second channel in a); RGB(A) is r, g, b(, a)."]
LAYOUT_NOTE = {
    "ktx2": ["Layout ktx2: each texture is a 2-D array texture, layer = first layer + frame % frames."],
    "dds": ["Layout dds: each texture is a 2-D array texture (DX10 arraySize), layer as for ktx2."],
    "stack-png": ["Layout stack-png: each texture is one 2-D texture, H x layers tall: layer z is",
                  "rows z * H .. z * H + H - 1.", *PNG_CHANNELS],
    "slices": ["Layout slices: load NAME_0000.png, NAME_0001.png ... as the layers of one 2-D",
               "array texture (layer = the file's number).", *PNG_CHANNELS],
}
PREAMBLE = {
    "hlsl": ["// #include it. The textures get no register(): add one to each, or let the",
             "// compiler assign them (reflection names them)."],
    "glsl": ["// #include (or paste) it after `#version 450`; #define STBN_BINDING first to move",
             "// the textures' bindings (STBN_BINDING + 0, + 1, ...).",
             "#ifndef STBN_BINDING", "#define STBN_BINDING 0", "#endif"],
    "wgsl": ["// Paste it into (or prepend it to) your module; edit STBN_GROUP / STBN_BINDING to",
             "// move the textures' bindings (STBN_BINDING + 0, + 1, ...).",
             "const STBN_GROUP: u32 = 0u;", "const STBN_BINDING: u32 = 0u;"],
}


def _uint(value):
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 1 << 31:
        raise ValueError(f"plan: refusing number {value!r} in shader code")
    return value


def _ident(name):
    """name as an identifier part: runs of other characters become one _ (so no __,
    which GLSL reserves), none at either end."""
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_") or "pass"


def _names(plan):
    """(texture identifiers by texture name, pass identifier parts by pass name), all
    distinct: a later pass whose name clashes after _ident gets _2, _3, ..."""
    tex = {t["name"]: "stbn_" + _ident(t["name"]) for t in plan["textures"]}
    taken, passes = set(tex.values()) | set(HELPERS), {}
    for p in plan["passes"]:
        base = part = _ident(p["name"])
        n = 1
        while "stbn_" + part in taken:
            n += 1
            part = f"{base}_{n}"
        taken.add("stbn_" + part)
        passes[p["name"]] = part
    return tex, passes


def _check(plan):
    if plan.get("layout") not in ("ktx2", "dds", "stack-png", "slices"):
        raise ValueError(f"plan: refusing layout {plan.get('layout')!r}")
    if any(not isinstance(t.get("name"), str) or not TEXTURE.fullmatch(t["name"]) for t in plan["textures"]):
        raise ValueError("plan: refusing a texture name in shader code")
    storage = {}
    for t in plan["textures"]:
        if t.get("storage") not in ("unorm8", "unorm16", "half", "float"):
            raise ValueError(f"plan: refusing texture storage {t.get('storage')!r}")
        storage[t["name"]] = t["storage"]
        for v in (*t["size"], t["layers"]):
            _uint(v)
    for p in plan["passes"]:
        if not isinstance(p.get("name"), str) or not NAME.fullmatch(p["name"]):
            raise ValueError(f"plan: refusing pass name {p.get('name')!r}")
        if p.get("sampling") not in SAMPLINGS:
            raise ValueError(f"plan: refusing sampling {p.get('sampling')!r}")
        for v in (*p["size"], p["depth"], p.get("layers", p["depth"]), p["spp"]):
            _uint(v)
        if not p["samples"] or p["depth"] < 1 or any(v < 1 for v in p["size"]):
            raise ValueError(f"plan: refusing pass {p['name']}: no samples, frames or pixels")
        for s in p["samples"]:
            chans = [s["channels"]] + ([s["pdf"]["channels"]] if "pdf" in s else [])
            texs = [s["texture"]] + ([s["pdf"]["texture"]] if "pdf" in s else [])
            if not all(isinstance(c, str) and CHANNELS.fullmatch(c) for c in chans) or \
                    len(chans[0]) != len(SAMPLINGS[p["sampling"]][1]) or any(t not in storage for t in texs):
                raise ValueError(f"plan: refusing sample of pass {p['name']}: channels {chans!r}, "
                                 f"textures {texs!r}")
            for v in (*s["offset"], s.get("first_layer", 0)):
                _uint(v)
    return storage


def _contents(texture):
    """What each channel holds (pass label.component), if the plan's names are plain."""
    parts = []
    for k, c in enumerate(texture["channels"]):
        plain = c is None or (NAME.fullmatch(str(c.get("label")))
                              and COMPONENT.fullmatch(str(c.get("component"))))
        if not plain:
            return "channels: see scene.json"
        parts.append("rgba"[k] + "=" + ("0" if c is None else f"{c['label']}.{c['component']}"))
    return ", ".join(parts)


def _returns(p):
    """(components returned, what they hold)."""
    n = len(SAMPLINGS[p["sampling"]][1])
    if p["sampling"] == "scalar":
        return 1, "the threshold in [0, 1)"
    if p["sampling"] == "envmap":
        return 4, ("xyz: the unit direction (z up: theta from +z, phi from +x towards +y), "
                   "w: its pdf per steradian (weigh the sample by 1 / w)")
    if p["sampling"].startswith("vector"):
        return n, "components in [-1, 1]" if p.get("range") == "signed" else "components in [0, 1)"
    pdf = {"cosine": ", cosine-distributed about +z (pdf = z / pi)",
           "hemisphere": ", uniform on the +z hemisphere (pdf = 1 / (2 pi))",
           "unitvec3": ", uniform on the sphere (pdf = 1 / (4 pi))",
           "unitvec2": ", uniform on the circle (pdf = 1 / (2 pi))"}[p["sampling"]]
    return n, "a unit vector" + pdf


def generate(plan, lang):
    """The shader text of one language ("hlsl", "glsl", "wgsl") for the plan."""
    storage = _check(plan)
    L = LANG[lang]
    kind = "stack" if plan["layout"] == "stack-png" else "array"
    tex_id, pass_id = _names(plan)
    f4, u, u2 = L["float"][3], L["uint"], L["uint2"]
    out = [f"// stbn scene shader code ({lang}), written with the scene's textures from the data "
           "in its scene.json.",
           "// Import every texture as linear data: no sRGB, no mipmaps, no compression; they are",
           "// read with texel fetches (point, never filtered). Each function takes the screen pixel",
           "// and the frame number (and the sample for spp > 1); the tile repeats over the screen.",
           *("// " + line for line in LAYOUT_NOTE[plan["layout"]]), *PREAMBLE[lang], ""]
    for i, t in enumerate(plan["textures"]):
        w, h = t["size"]
        out.append(f"// {t['name']}: {_uint(w)}x{_uint(h)}, {_uint(t['layers'])} layer(s), "
                   f"{storage[t['name']]}; {_contents(t)}")
        out.append(L["declare"].format(i=i, type=L["texture"][kind], name=tex_id[t["name"]]))
    out.append("")
    # The fetch: the pixel wrapped into the tile and moved by the reader's offset.
    params = [("t", L["texture"][kind]), ("pixel", u2), ("offset", u2), ("tile", u2), ("layer", u)]
    out.append(_signature(L, f4, "stbn_texel", params) + " {")
    out.append("    " + L["let"].format(type=u2, name="xy", value="(pixel % tile + offset) % tile"))
    out.append(f"    return {L['load'][kind]};")
    out.append("}")
    for b in (8, 16):   # a unorm fetch reads q / (2^b - 1): back to q, then the centre of its level
        out.append(_signature(L, f4, f"stbn_unorm{b}", [("c", f4)])
                   + f" {{ return (round(c * {(1 << b) - 1}.0) + 0.5) / {1 << b}.0; }}")
    for p in plan["passes"]:
        out += [""] + _pass(L, p, pass_id[p["name"]], tex_id, storage)
    return "\n".join(out) + "\n"


def _signature(L, ret, name, params):
    return L["fn"].format(ret=ret, name=name, params=", ".join(L["param"].format(name=a, type=ty)
                                                              for a, ty in params))


def _pass(L, p, part, tex_id, storage):
    u, u2 = L["uint"], L["uint2"]
    n, holds = _returns(p)
    ret = L["float"][n - 1]
    spp = len(p["samples"])
    w, h = p["size"]
    reads = [f"sample {i}: {s['texture']}.{s['channels']}"
             + (f" + pdf {s['pdf']['texture']}.r" if "pdf" in s else "") for i, s in enumerate(p["samples"])]
    out = [f"// pass {p['name']}: {p['sampling']}, {spp} sample(s), {p['depth']} frame(s), tile {w}x{h}; "
           f"returns {holds}", "// reads " + "; ".join(reads)]
    consts = {"TILE": (u2, f"{u2}({w}u, {h}u)"), "FRAMES": (u, f"{p['depth']}u"),
              "LAYERS": (u, f"{p.get('layers', p['depth'])}u"), "SPP": (u, f"{spp}u")}
    for k, (ty, value) in consts.items():
        out.append(L["const"].format(type=ty, name=f"STBN_{k}_{part}", value=value))
    out.append(L["array"].format(type=u, name=f"STBN_FIRST_LAYER_{part}", n=spp,
                                 values=", ".join(f"{s.get('first_layer', 0)}u" for s in p["samples"])))
    out.append(L["array"].format(type=u2, name=f"STBN_OFFSET_{part}", n=spp,
                                 values=", ".join(f"{u2}({s['offset'][0]}u, {s['offset'][1]}u)"
                                                  for s in p["samples"])))
    params = [("pixel", u2), ("frame", u)] + ([("sample_index", u)] if spp > 1 else [])
    out.append(_signature(L, ret, f"stbn_{part}", params) + " {")
    out.append("    " + L["let"].format(type=u, name="layer", value=f"frame % STBN_FRAMES_{part}"))
    index = f"sample_index % STBN_SPP_{part}" if spp > 1 else "0u"
    out.append("    " + L["let"].format(type=u, name="s", value=index))

    def value(s, index):
        def fetch(texture, channels):
            texel = (f"stbn_texel({tex_id[texture]}, pixel, STBN_OFFSET_{part}[{index}], STBN_TILE_{part}, "
                     f"STBN_FIRST_LAYER_{part}[{index}] + layer)")
            st = storage[texture]
            if st.startswith("unorm"):
                texel = f"stbn_unorm{8 if st == 'unorm8' else 16}({texel})"
            return f"{texel}.{channels}", st
        v, st = fetch(s["texture"], s["channels"])
        if p.get("signed") and st.startswith("unorm"):
            v = f"({v} * 2.0 - 1.0)"
        if p["sampling"] in UNIT:
            v = f"normalize({v})"
        if "pdf" in s:
            v = f"{ret}({v}, {fetch(s['pdf']['texture'], s['pdf']['channels'][:1])[0]})"
        return v

    def where(s):
        return s["texture"], s["channels"], s.get("pdf")
    same = all(where(s) == where(p["samples"][0]) for s in p["samples"])
    if not same:    # samples in different textures or channels: one branch each
        for i, s in enumerate(p["samples"][:-1]):
            out.append(f"    if (s == {i}u) {{ return {value(s, i)}; }}")
    out.append(f"    return {value(p['samples'][-1], 's' if same else spp - 1)};")
    out.append("}")
    return out


def sources(plan):
    """File name -> text of the three files."""
    return {name: generate(plan, lang) for lang, name in FILES.items()}
