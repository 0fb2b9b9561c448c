"""The shader code scenes write (stbn_scene.hlsl, .glsl, .wgsl) compiled by real compilers:
naga inside wgpu for WGSL, Khronos' glslangValidator for GLSL (Vulkan and OpenGL) and
HLSL; and a real graphics client: wgpu on a Vulkan device (Mesa's lavapipe here)
uploads every texture format and layout scenes write, reads every texel back in a
compute pass, and runs the generated WGSL and HLSL (as SPIR-V) functions against the
scene's own textures, compared with the member masks' values. Each part skips, saying
why, where its tool or a Vulkan device is missing."""
import hashlib
import json
import re
import shutil
import struct
import subprocess

import numpy as np
import pytest

from conftest import generate_members, write_exr
from stbn import scene, shaders
from stbn.scene_output import build
from test_scene_build import read_ktx2, read_oiio

# tile 17x16 (272 values a frame: 16 bits asked -> 9 kept -> unorm16); the envmap's own
# 8x6 tile. Between them the textures take all 8 formats.
PASSES = [
    {"name": "dither", "sampling": "scalar", "depth": 4, "bits": 16},           # R16
    {"name": "ao", "sampling": "cosine", "depth": 4},                           # RGBA8 with grain_s1
    {"name": "grain", "sampling": "scalar", "depth": 4, "spp": 2},              # s0: dither's mask, offset
    {"name": "w4", "sampling": "scalar", "spp": 2, "spp_axis": "w", "depth": 2},  # R8, 4 layers
    {"name": "vec", "sampling": "vector2", "range": "signed", "depth": 2},      # RG8
    {"name": "uv", "sampling": "unitvec2", "bits": 16, "depth": 2},             # RG16
]
FLOATS = [
    {"name": "h", "sampling": "scalar", "encoding": "float", "depth": 2},       # R16F
    {"name": "env", "sampling": "envmap", "image": "sky.exr", "tile": [8, 6], "depth": 2,
     "bits": 16},                                                               # RGBA16 + R32F pdf
]
FORMATS = ["R8", "RG8", "RGBA8", "R16", "RG16", "RGBA16", "R16F", "R32F"]
# the texture format a header names (Vulkan VkFormat, DXGI_FORMAT numbers from their specs)
VK = {9: "r8unorm", 16: "rg8unorm", 37: "rgba8unorm", 70: "r16unorm", 77: "rg16unorm",
      91: "rgba16unorm", 76: "r16float", 100: "r32float"}
DXGI = {61: ("r8unorm", "u1", 1), 49: ("rg8unorm", "u1", 2), 28: ("rgba8unorm", "u1", 4),
        56: ("r16unorm", "<u2", 1), 35: ("rg16unorm", "<u2", 2), 11: ("rgba16unorm", "<u2", 4),
        54: ("r16float", "<f2", 1), 41: ("r32float", "<f4", 1)}
FUNCTION = re.compile(r"// pass (\S+): .*\n(?:.*\n)*?fn (stbn_\w+)\(pixel: vec2<u32>, frame: u32"
                      r"(, sample_index: u32)?\) -> (f32|vec(\d)<f32>)")


def sky(folder):
    px = np.full((8, 16, 3), 0.05)
    px[2:4, 5:7] = 40.0                 # a bright sun: the pdf spans a wide range
    return write_exr(folder / "sky.exr", px)


def plan_of(folder, layout, passes, tile=(17, 16)):
    return scene.plan(scene.parse({"tile": list(tile), "seed": 0, "layout": layout, "pass": passes}),
                      scene.local_images(folder))


def functions(wgsl):
    """(pass name, function, takes a sample, components returned) of each generated function."""
    return [(m[1], m[2], bool(m[3]), int(m[5] or 1)) for m in FUNCTION.finditer(wgsl)]


@pytest.fixture(scope="module")
def gpu():
    """A wgpu device on a Vulkan adapter with 16-bit unorm textures, or a skip saying why."""
    wgpu = pytest.importorskip("wgpu", reason="wgpu (the test extra) is not installed")
    try:
        adapters = [a for a in wgpu.gpu.enumerate_adapters_sync()
                    if a.info.get("backend_type") == "Vulkan"]
    except Exception as e:                        # no loader, no driver
        pytest.skip(f"no Vulkan adapter: {e}")
    if not adapters:
        pytest.skip("no Vulkan adapter (Debian: apt-get install mesa-vulkan-drivers for lavapipe)")
    adapter = adapters[0]
    if "texture-format16bit-norm" not in adapter.features:
        pytest.skip(f"{adapter.info['device']} lacks texture-format16bit-norm (R16 unorm textures)")
    return wgpu, adapter.request_device_sync(required_features=["texture-format16bit-norm"])


@pytest.fixture(scope="module")
def naga():
    """A wgpu device on any adapter (Vulkan, GL, ...): its naga validates WGSL."""
    wgpu = pytest.importorskip("wgpu", reason="wgpu (the test extra) is not installed")
    try:
        adapter = wgpu.gpu.request_adapter_sync(power_preference="low-power")
    except Exception as e:
        pytest.skip(f"no wgpu adapter: {e}")
    if adapter is None:
        pytest.skip("no wgpu adapter (Debian: apt-get install mesa-vulkan-drivers for lavapipe)")
    return adapter.request_device_sync()


def glslang():
    tool = shutil.which("glslangValidator")
    if tool is None:
        pytest.skip("glslangValidator missing (Debian: apt-get install glslang-tools)")
    return tool


# --- the generated code compiles ------------------------------------------------------

# names that clash once made identifiers: "a-b"/"a_b", a texture's and a helper's name
ODD = [{"name": "a-b", "sampling": "vector3", "depth": 2}, {"name": "a_b", "sampling": "scalar"},
       {"name": "tex0_a_b", "sampling": "hemisphere", "spp": 3},
       {"name": "texel", "sampling": "unitvec3"}, {"name": "_", "sampling": "vector4", "range": "signed"},
       {"name": "9", "sampling": "vector2"}]


def entry(lang, wgsl):
    """A compute entry point calling every function, so each is compiled as used."""
    calls = []
    for _, fn, sampled, n in functions(wgsl):
        call = f"{fn}(g.xy, g.z" + (", g.x)" if sampled else ")")
        ones = {"hlsl": f"float{n}(" + ", ".join(["1.0"] * n) + ")", "glsl": f"vec{n}(1.0)",
                "wgsl": f"vec{n}<f32>(1.0)"}[lang]
        calls.append(call if n == 1 else f"dot({call}, {ones})")
    total = " + ".join(calls)
    return {"hlsl": "RWStructuredBuffer<float> stbn_out;\n[numthreads(1, 1, 1)]\n"
                    f"void main(uint3 g : SV_DispatchThreadID) {{ stbn_out[0] = {total}; }}\n",
            "glsl": "layout(std430, binding = 60) buffer Out { float stbn_out[]; };\n"
                    "layout(local_size_x = 1) in;\n"
                    f"void main() {{ uvec3 g = gl_GlobalInvocationID; stbn_out[0] = {total}; }}\n",
            "wgsl": "@group(1) @binding(0) var<storage, read_write> stbn_out: array<f32>;\n"
                    "@compute @workgroup_size(1) fn main(@builtin(global_invocation_id) g: vec3<u32>) "
                    f"{{ stbn_out[0] = {total}; }}\n"}[lang]


def compile_hlsl_glsl(tool, folder, lang, text):
    path = folder / f"t.{'comp' if lang == 'glsl' else 'hlsl'}"
    runs = ([["-V"], ["-G"]] if lang == "glsl" else [["-D", "-V", "-e", "main", "-S", "comp"]])
    path.write_text(("#version 450\n" if lang == "glsl" else "") + text)
    for flags in runs:
        r = subprocess.run([tool, *flags, "-o", str(folder / "t.spv"), str(path)],
                           capture_output=True, text=True)
        assert r.returncode == 0, f"{lang} {flags}: {r.stdout}{r.stderr}"


def odd_plan(folder, layout):
    sky(folder)
    passes = PASSES + ODD + (FLOATS if layout in ("ktx2", "dds") else [])
    return passes, shaders.sources(plan_of(folder, layout, passes))


@pytest.mark.parametrize("layout", ["ktx2", "stack-png"])
def test_identifiers_are_distinct(layout, tmp_path):
    passes, code = odd_plan(tmp_path, layout)
    found = functions(code["stbn_scene.wgsl"])
    assert [f[0] for f in found] == [p["name"] for p in passes]
    names = [f[1] for f in found]
    assert len(set(names)) == len(names) and "stbn_texel_2" in names and "stbn_a_b_2" in names
    assert "stbn_9" in names and "stbn_pass" in names          # "9" and "_"
    assert not any("__" in n for n in re.findall(r"\b\w*stbn\w*", "".join(code.values())))
    for lang, pixel in (("hlsl", "uint2"), ("glsl", "uvec2")):   # the same functions in each language
        assert re.findall(rf"\b(stbn_\w+)\({pixel} pixel", code[f"stbn_scene.{lang}"]) == names


@pytest.mark.parametrize("layout", ["ktx2", "dds", "stack-png", "slices"])
def test_wgsl_compiles(naga, layout, tmp_path):
    _, code = odd_plan(tmp_path, layout)
    wgsl = code["stbn_scene.wgsl"]
    naga.create_shader_module(code=wgsl + entry("wgsl", wgsl))     # naga parses and validates


@pytest.mark.parametrize("layout", ["ktx2", "dds", "stack-png", "slices"])
def test_glsl_and_hlsl_compile(layout, tmp_path):
    tool = glslang()
    _, code = odd_plan(tmp_path, layout)
    wgsl = code["stbn_scene.wgsl"]
    for lang in ("hlsl", "glsl"):
        compile_hlsl_glsl(tool, tmp_path, lang, code[f"stbn_scene.{lang}"] + entry(lang, wgsl))


def test_a_compile_error_is_caught(naga, tmp_path):
    """The checks above can fail: a broken line is refused by each compiler."""
    tool = glslang()
    plan = plan_of(tmp_path, "ktx2", PASSES[:1])
    code = shaders.sources(plan)
    wgsl = code["stbn_scene.wgsl"].replace("% STBN_FRAMES_dither", "% STBN_FRAMES_missing")
    with pytest.raises(Exception, match="STBN_FRAMES_missing"):
        naga.create_shader_module(code=wgsl + entry("wgsl", wgsl))
    for lang in ("hlsl", "glsl"):
        text = code[f"stbn_scene.{lang}"].replace("frame % STBN_FRAMES_dither", "frame % STBN_FRAMES_missing")
        with pytest.raises(AssertionError, match="STBN_FRAMES_missing"):
            compile_hlsl_glsl(tool, tmp_path, lang, text + entry(lang, wgsl))


@pytest.mark.parametrize("where,bad", [
    (("passes", 0, "name"), "x\n} fn evil() {"), (("passes", 0, "sampling"), "scalar; evil"),
    (("passes", 0, "depth"), "4u); evil("), (("passes", 0, "depth"), -1), (("passes", 0, "spp"), True),
    (("passes", 0, "samples", 0, "channels"), "r); evil"), (("passes", 0, "samples", 0, "channels"), "rgbax"),
    (("passes", 0, "samples", 0, "offset"), [0, "1u"]), (("passes", 0, "samples", 0, "first_layer"), 1 << 40),
    (("passes", 0, "samples", 0, "texture"), "nowhere"), (("textures", 0, "name"), "tex0_x\n evil"),
    (("textures", 0, "storage"), "unorm8; evil"), (("layout", ), "png"), (("passes", 0, "samples"), []),
])
def test_a_plan_from_elsewhere_cannot_inject_code(tmp_path, where, bad):
    """A plan from a server becomes code only through checked names and numbers: a bad
    one fails the build before any mask is made or file written."""
    plan = plan_of(tmp_path, "ktx2", PASSES[:2])
    node = plan
    for k in where[:-1]:
        node = node[k]
    node[where[-1]] = bad
    made = []
    with pytest.raises(ValueError, match="^plan: refusing"):
        build(plan, tmp_path / "out", lambda m: made.append(m) or np.zeros(0))
    assert made == [] and not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == []


# --- a real client reads the textures and runs the functions ----------------------------

@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Every layout of the scene built from one set of member masks: layout -> (plan,
    folder), plus the members' values (as a build reads them: the npy twins)."""
    tmp = tmp_path_factory.mktemp("shader-scenes")
    sky(tmp)
    plans = {layout: plan_of(tmp, layout, PASSES + (FLOATS if layout in ("ktx2", "dds") else []))
             for layout in ("ktx2", "dds", "stack-png", "slices")}
    values = generate_members(plans["ktx2"], tmp / "members")
    built = {}
    for layout, plan in plans.items():
        record = build(plan, tmp / layout, lambda m: values[m["key"]])
        assert [f["name"] for f in record["shaders"]] == list(shaders.FILES.values())
        for f in record["shaders"]:     # listed with their digests, like the textures
            data = (tmp / layout / f["name"]).read_bytes()
            assert f["sha256"] == hashlib.sha256(data).hexdigest() and f["bytes"] == len(data)
        built[layout] = (plan, tmp / layout)
    assert sorted({t["format"] for t in plans["ktx2"]["textures"]}) == sorted(FORMATS)
    return built, values


def read_texture(folder, layout, record_texture):
    """(wgpu format, texels (layers, H, W, C) as stored) of one texture's files, read by
    pyktx2, from the DX10 header, or by OpenImageIO."""
    files = [folder / f["name"] for f in record_texture["files"]]
    if layout == "ktx2":
        k, texels = read_ktx2(files[0])
        return VK[k.vkFormat.value], texels
    if layout == "dds":
        data = files[0].read_bytes()
        h, w = struct.unpack_from("<2I", data, 12)
        dxgi, dim, _, layers = struct.unpack_from("<4I", data, 128)
        fmt, dtype, n = DXGI[dxgi]
        assert data[:4] == b"DDS " and data[84:88] == b"DX10" and dim == 3      # TEXTURE2D
        return fmt, np.frombuffer(data, dtype, offset=148).reshape(layers, h, w, n)
    images = [read_oiio(f) for f in files]
    if layout == "stack-png":
        (image,) = images
        texels = image.reshape(record_texture["layers"], -1, *image.shape[1:])
    else:
        texels = np.stack(images)
    n = {1: 1, 2: 2, 3: 4, 4: 4}[texels.shape[-1]]     # no RGB formats: RGB gets an A of 0
    texels = np.concatenate([texels, np.zeros(texels.shape[:3] + (n - texels.shape[-1],), texels.dtype)], -1)
    return {1: "r", 2: "rg", 4: "rgba"}[n] + ("8unorm" if texels.dtype == np.uint8 else "16unorm"), texels


def upload(gpu, fmt, texels, stacked):
    """A sampled texture of the texels: a 2-D array (layer = frame), or for stack-png one
    2-D texture of the layers stacked vertically."""
    wgpu, device = gpu
    d, h, w, _ = texels.shape
    size = (w, d * h, 1) if stacked else (w, h, d)
    tex = device.create_texture(size=size, format=fmt, dimension="2d",
                                usage=wgpu.TextureUsage.TEXTURE_BINDING | wgpu.TextureUsage.COPY_DST)
    data = np.ascontiguousarray(texels)
    device.queue.write_texture({"texture": tex, "origin": (0, 0, 0)}, data.tobytes(),
                               {"offset": 0, "bytes_per_row": w * data.shape[-1] * data.itemsize,
                                "rows_per_image": size[1]}, size)
    return tex.create_view(dimension="2d" if stacked else "2d-array")


def run_compute(gpu, code, views, stacked, out_floats, grid):
    """Run entry point main over grid with the views at group 0 (bindings 0..) and a
    storage buffer of out_floats f32 at group 1; returns the buffer."""
    wgpu, device = gpu
    module = device.create_shader_module(code=code)
    tex_layout = device.create_bind_group_layout(entries=[
        {"binding": i, "visibility": wgpu.ShaderStage.COMPUTE,
         "texture": {"sample_type": "unfilterable-float", "view_dimension": "2d" if stacked else "2d-array"}}
        for i in range(len(views))])
    out_layout = device.create_bind_group_layout(entries=[
        {"binding": 0, "visibility": wgpu.ShaderStage.COMPUTE, "buffer": {"type": "storage"}}])
    buf = device.create_buffer(size=4 * out_floats, usage=wgpu.BufferUsage.STORAGE | wgpu.BufferUsage.COPY_SRC)
    pipeline = device.create_compute_pipeline(
        layout=device.create_pipeline_layout(bind_group_layouts=[tex_layout, out_layout]),
        compute={"module": module, "entry_point": "main"})
    groups = [device.create_bind_group(layout=tex_layout, entries=[
                  {"binding": i, "resource": v} for i, v in enumerate(views)]),
              device.create_bind_group(layout=out_layout, entries=[
                  {"binding": 0, "resource": {"buffer": buf, "offset": 0, "size": 4 * out_floats}}])]
    encoder = device.create_command_encoder()
    cpass = encoder.begin_compute_pass()
    cpass.set_pipeline(pipeline)
    for i, g in enumerate(groups):
        cpass.set_bind_group(i, g)
    cpass.dispatch_workgroups(*grid)
    cpass.end()
    device.queue.submit([encoder.finish()])
    return np.frombuffer(device.queue.read_buffer(buf), np.float32)


READ_BACK = """@group(0) @binding(0) var t: {tex};
@group(1) @binding(0) var<storage, read_write> o: array<vec4<f32>>;
@compute @workgroup_size(1) fn main(@builtin(global_invocation_id) g: vec3<u32>) {{
    let w = textureDimensions(t).x;
    o[(g.z * {rows}u + g.y) * w + g.x] = textureLoad(t, vec2<i32>(g.xy), {layer} 0);
}}
"""


@pytest.mark.parametrize("layout", ["ktx2", "dds", "stack-png", "slices"])
def test_every_texel_reads_back_on_the_gpu(gpu, scenes, layout):
    """Each file, uploaded as an engine would (its header's format; PNG 8/16-bit as
    R/RG/RGBA unorm), reads back through textureLoad as the texels stored: UNORM q as
    q / (2^b - 1) exactly recoverable, half and float bit for bit."""
    built, _ = scenes
    plan, folder = built[layout]
    record = json.loads((folder / "scene.json").read_text())
    stacked = layout == "stack-png"
    seen = set()
    for t in record["textures"]:
        fmt, texels = read_texture(folder, layout, t)
        d, h, w, n = texels.shape
        assert [d, h, w] == [t["layers"], t["size"][1], t["size"][0]]
        seen.add(fmt)
        view = upload(gpu, fmt, texels, stacked)
        code = READ_BACK.format(tex="texture_2d<f32>" if stacked else "texture_2d_array<f32>",
                                rows=d * h if stacked else h, layer="" if stacked else "i32(g.z),")
        got = run_compute(gpu, code, [view], stacked, 4 * d * h * w,
                          (w, d * h, 1) if stacked else (w, h, d)).reshape(d, h, w, 4)[..., :n]
        if texels.dtype.kind == "u":
            top = np.iinfo(texels.dtype).max
            q = np.round(got.astype(np.float64) * top)
            np.testing.assert_array_equal(q, texels, err_msg=t["name"])
            assert np.all(np.abs(got - texels / top) <= 1e-6)
        else:
            np.testing.assert_array_equal(got, texels.astype(np.float32), err_msg=t["name"])
    want = {"ktx2": 8, "dds": 8, "stack-png": 5, "slices": 5}[layout]    # PNG: no float, no envmap
    assert len(seen) == want, seen


def expected(plan, values, p, frames):
    """What pass p's function should return for each sample, frames 0..frames-1 at
    every pixel of its tile: (values (spp, frames, H, W, n), tolerance) from the masks."""
    w, h = p["size"]
    storage = {t["name"]: t["storage"] for t in plan["textures"]}
    out, tol = [], []
    for sample in p["samples"]:
        m = next(m for m in plan["members"] if m["key"] == sample["key"])
        v = values[m["key"]]
        ox, oy = sample["offset"]
        layers = sample["first_layer"] + np.arange(frames)
        v = v[layers][:, (np.arange(h) + oy) % h][:, :, (np.arange(w) + ox) % w]
        direction = v[..., :3] if "pdf" in sample else v
        st = storage[sample["texture"]]
        if st.startswith("unorm"):       # the centre of the stored level, in float32 as the GPU
            b = 8 if st == "unorm8" else 16
            c = direction * 0.5 + 0.5 if m["signed"] else direction
            q = np.clip(np.floor(c * (1 << b)), 0, (1 << b) - 1)
            dec = ((q + 0.5) / (1 << b)).astype(np.float32)
            dec = dec * np.float32(2) - np.float32(1) if m["signed"] else dec
            err = (2.0 if m["signed"] else 1.0) / (1 << b)
            tol.append(1e-6 if p["sampling"] in shaders.UNIT else 0.0)
            assert np.all(np.abs(dec - direction) <= err)   # what the texture can hold of the mask
        else:   # half: within its precision of the mask (the read-back test checks its bits)
            dec = direction.astype(np.float32)
            tol.append(2.0 ** -11 if st == "half" else 0.0)
        if p["sampling"] in shaders.UNIT:
            dec = dec / np.linalg.norm(dec.astype(np.float64), axis=-1, keepdims=True)
        if "pdf" in sample:
            dec = np.concatenate([dec, v[..., 3:].astype(np.float32)], -1)
        out.append(dec)
    return np.stack(out), max(tol)


def runner(lang, folder, part, fn, sampled, n, size):
    """The generated file of lang plus a compute entry main that writes pass part's
    function at each pixel of its tile, frame and sample (called with pixel + 3 tiles,
    frame + 5 depths, sample + 7 spp: the wrapping is exercised): WGSL text, or for
    HLSL SPIR-V from glslangValidator, its textures given registers t0, t1, ... in
    declaration order as the file's comment asks (binding i, as in WGSL)."""
    w, h = size
    args = "g.xy + 3u * STBN_TILE_{0}, f + 5u * STBN_FRAMES_{0}".format(part)
    args += ", s + 7u * STBN_SPP_{0}".format(part) if sampled else ""
    store = "\n".join(f"    stbn_out[i + {k}u] = v" + (f"[{k}]" if n > 1 else "") + ";" for k in range(n))
    if lang == "wgsl":
        return (folder / "stbn_scene.wgsl").read_text() + f"""
@group(1) @binding(0) var<storage, read_write> stbn_out: array<f32>;
@compute @workgroup_size(1) fn main(@builtin(global_invocation_id) g: vec3<u32>) {{
    let s = g.z / STBN_FRAMES_{part};
    let f = g.z % STBN_FRAMES_{part};
    let v = {fn}({args});
    let i = ((g.z * {h}u + g.y) * {w}u + g.x) * {n}u;
{store}
}}
"""
    count = iter(range(1 << 10))
    text = re.sub(r"^(Texture2D(?:Array)?<float4> stbn_\w+);$", lambda m: f"{m[1]} : register(t{next(count)});",
                  (folder / "stbn_scene.hlsl").read_text(), flags=re.M)
    src = folder.parent / f"run_{folder.name}_{part}.hlsl"
    src.write_text(text + f"""
RWStructuredBuffer<float> stbn_out : register(u0, space1);
[numthreads(1, 1, 1)]
void main(uint3 g : SV_DispatchThreadID) {{
    uint s = g.z / STBN_FRAMES_{part};
    uint f = g.z % STBN_FRAMES_{part};
    float{n if n > 1 else ""} v = {fn}({args});
    uint i = ((g.z * {h}u + g.y) * {w}u + g.x) * {n}u;
{store}
}}
""")
    spv = src.with_suffix(".spv")
    r = subprocess.run([glslang(), "-D", "-V", "-e", "main", "-S", "comp", "-o", str(spv), str(src)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    return spv.read_bytes()


@pytest.mark.parametrize("lang", ["wgsl", "hlsl"])
@pytest.mark.parametrize("layout", ["ktx2", "dds", "stack-png", "slices"])
def test_generated_functions_return_the_masks(gpu, scenes, layout, lang):
    """Every pass's function (WGSL; HLSL compiled to SPIR-V), run on the GPU against the
    scene's own textures for each sample, frame and pixel, returns the mask's value:
    exactly the centre of the stored UNORM level (to 1e-6 after renormalising unit
    vectors), half within its precision and float as stored; and the stored level
    holds the npy mask's value."""
    built, values = scenes
    plan, folder = built[layout]
    record = json.loads((folder / "scene.json").read_text())
    stacked = layout == "stack-png"
    views = [upload(gpu, *read_texture(folder, layout, t), stacked) for t in record["textures"]]
    found = functions((folder / "stbn_scene.wgsl").read_text())
    assert [f[0] for f in found] == [p["name"] for p in plan["passes"]]
    for p, (_, fn, sampled, n) in zip(plan["passes"], found):
        w, h = p["size"]
        frames, spp = p["depth"], len(p["samples"])
        code = runner(lang, folder, fn[len("stbn_"):], fn, sampled, n, (w, h))
        got = run_compute(gpu, code, views, stacked, spp * frames * h * w * n,
                          (w, h, frames * spp)).reshape(spp, frames, h, w, n)
        want, tol = expected(plan, values, p, frames)
        assert want.shape == got.shape, p["name"]
        if tol == 0:
            np.testing.assert_array_equal(got, want, err_msg=p["name"])
        else:
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=tol, err_msg=p["name"])
