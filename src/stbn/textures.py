"""Engine textures: KTX2 and DDS 2-D arrays, vertical-stack PNGs and per-frame PNGs.

Written from the container specifications (Khronos KTX 2.0 with its Data Format
Descriptor 1.3 basic block; Microsoft DDS with the DX10 extension header), uncompressed,
one mip level, layer z = frame z, rows top to bottom. Every writer takes texels that
are already encoded (uint8, uint16, float16 or float32 arrays of shape (D, H, W, C)),
so all layouts of one texture hold the same texel values. Files contain no time stamps.
"""
import math
import pathlib
import struct

import numpy as np

from stbn import masks

# name -> (Vulkan VkFormat, DXGI_FORMAT, channels, NumPy type)
FORMATS = {
    "R8": (9, 61, 1, np.uint8), "RG8": (16, 49, 2, np.uint8), "RGBA8": (37, 28, 4, np.uint8),
    "R16": (70, 56, 1, np.uint16), "RG16": (77, 35, 2, np.uint16), "RGBA16": (91, 11, 4, np.uint16),
    "R16F": (76, 54, 1, np.float16), "R32F": (100, 41, 1, np.float32),
}
# name -> (VkFormat, DXGI_FORMAT) as the two APIs spell them
API_NAMES = {
    "R8": ("VK_FORMAT_R8_UNORM", "DXGI_FORMAT_R8_UNORM"),
    "RG8": ("VK_FORMAT_R8G8_UNORM", "DXGI_FORMAT_R8G8_UNORM"),
    "RGBA8": ("VK_FORMAT_R8G8B8A8_UNORM", "DXGI_FORMAT_R8G8B8A8_UNORM"),
    "R16": ("VK_FORMAT_R16_UNORM", "DXGI_FORMAT_R16_UNORM"),
    "RG16": ("VK_FORMAT_R16G16_UNORM", "DXGI_FORMAT_R16G16_UNORM"),
    "RGBA16": ("VK_FORMAT_R16G16B16A16_UNORM", "DXGI_FORMAT_R16G16B16A16_UNORM"),
    "R16F": ("VK_FORMAT_R16_SFLOAT", "DXGI_FORMAT_R16_FLOAT"),
    "R32F": ("VK_FORMAT_R32_SFLOAT", "DXGI_FORMAT_R32_FLOAT"),
}
KTX2_IDENTIFIER = b"\xabKTX 20\xbb\r\n\x1a\n"
_DFD_CHANNEL = (0, 1, 2, 15)              # KHR_DF_CHANNEL_RGBSDA_R, G, B, ALPHA


def format_for(channels, storage):
    """The texture format holding `channels` (1..4) of storage unorm8, unorm16, half or
    float; 3 channels take a 4-channel format (no RGB formats in the DXGI list)."""
    width = {1: 1, 2: 2, 3: 4, 4: 4}[channels]
    name = {"unorm8": "R8 RG8 _ RGBA8", "unorm16": "R16 RG16 _ RGBA16",
            "half": "R16F", "float": "R32F"}[storage].split()
    if width > len(name):
        raise ValueError(f"{storage} textures have one channel, not {channels}")
    return name[width - 1]


def encode(values, storage):
    """Texels of values (D, H, W, C): unorm stores floor(v * 2^bits) clipped to
    2^bits - 1 (v in [0, 1]), half and float store v."""
    if storage in ("half", "float"):
        return np.asarray(values, dtype=np.float16 if storage == "half" else np.float32)
    bits = 8 if storage == "unorm8" else 16
    q = np.clip(np.floor(np.asarray(values, dtype=np.float64) * (1 << bits)), 0, (1 << bits) - 1)
    return q.astype(np.uint8 if bits == 8 else np.uint16)


def _pad(texels, fmt):
    """Texels widened with zero channels to the format's channel count, C-contiguous."""
    want = FORMATS[fmt][2]
    texels = np.asarray(texels, dtype=FORMATS[fmt][3])
    if texels.ndim != 4 or texels.shape[-1] > want:
        raise ValueError(f"{fmt} needs (D, H, W, <= {want}) texels, got {texels.shape}")
    if texels.shape[-1] < want:
        extra = np.zeros(texels.shape[:3] + (want - texels.shape[-1],), texels.dtype)
        texels = np.concatenate([texels, extra], axis=-1)
    return np.ascontiguousarray(texels.astype(texels.dtype.newbyteorder("<")))


def _dfd(fmt):
    """Data Format Descriptor: one basic block, RGBSDA model, linear, one sample per channel."""
    _, _, n, dtype = FORMATS[fmt]
    size = np.dtype(dtype).itemsize
    floating = np.dtype(dtype).kind == "f"
    block = struct.pack("<IHH4B4B8B", 0, 2, 24 + 16 * n,
                        1, 1, 1, 0,                  # RGBSDA, BT.709 primaries, linear, straight alpha
                        0, 0, 0, 0,                  # texel block 1x1x1x1 (stored minus one)
                        size * n, 0, 0, 0, 0, 0, 0, 0)
    for i in range(n):
        channel = _DFD_CHANNEL[i]
        if floating:   # KHR_DF_SAMPLE_DATATYPE_FLOAT | SIGNED; bounds -1.0 and 1.0 as floats
            qualifiers, lower, upper = 0xC0, 0xBF800000, 0x3F800000
        else:
            qualifiers, lower, upper = 0, 0, (1 << (8 * size)) - 1
        block += struct.pack("<HBB4BII", i * 8 * size, 8 * size - 1, channel | qualifiers,
                             0, 0, 0, 0, lower, upper)
    return struct.pack("<I", 4 + len(block)) + block


def _key_values(pairs):
    out = b""
    for key, value in sorted(pairs.items()):
        entry = key.encode() + b"\0" + value.encode() + b"\0"
        out += struct.pack("<I", len(entry)) + entry + b"\0" * (-len(entry) % 4)
    return out


def ktx2_bytes(texels, fmt):
    """A KTX2 file: a 2-D array texture of D layers (pixelDepth 0), one level, no
    supercompression."""
    vk, _, _, dtype = FORMATS[fmt]
    data = _pad(texels, fmt)
    d, h, w, _ = data.shape
    dfd = _dfd(fmt)
    kvd = _key_values({"KTXorientation": "rd", "KTXwriter": "stbn textures"})
    dfd_at = 12 + 36 + 32 + 24                    # identifier, header, index, one level
    kvd_at = dfd_at + len(dfd)
    align = math.lcm(data.shape[-1] * np.dtype(dtype).itemsize, 4)
    level_at = -(-(kvd_at + len(kvd)) // align) * align
    payload = data.tobytes()
    head = KTX2_IDENTIFIER + struct.pack(
        "<9I", vk, np.dtype(dtype).itemsize, w, h, 0, d, 1, 1, 0)
    head += struct.pack("<4I2Q", dfd_at, len(dfd), kvd_at, len(kvd), 0, 0)
    head += struct.pack("<3Q", level_at, len(payload), len(payload))
    body = head + dfd + kvd
    return body + b"\0" * (level_at - len(body)) + payload


def dds_bytes(texels, fmt):
    """A DDS file with the DX10 header: TEXTURE2D array of D slices, one mip each."""
    _, dxgi, n, dtype = FORMATS[fmt]
    data = _pad(texels, fmt)
    d, h, w, _ = data.shape
    pitch = w * n * np.dtype(dtype).itemsize
    # CAPS | HEIGHT | WIDTH | PITCH | PIXELFORMAT | MIPMAPCOUNT
    flags = 0x1 | 0x2 | 0x4 | 0x8 | 0x1000 | 0x20000
    pixel_format = struct.pack("<II4s5I", 32, 0x4, b"DX10", 0, 0, 0, 0, 0)   # DDPF_FOURCC
    header = struct.pack("<7I", 124, flags, h, w, pitch, 0, 1) + b"\0" * 44 + pixel_format
    header += struct.pack("<5I", 0x1000, 0, 0, 0, 0)                            # DDSCAPS_TEXTURE
    dx10 = struct.pack("<5I", dxgi, 3, 0, d, 0)          # TEXTURE2D, no flags, arraySize D
    return b"DDS " + header + dx10 + data.tobytes()


def png_images(texels, stack):
    """(H, W, C) array per PNG: one vertical stack (frame z at rows z*H .. z*H + H - 1)
    or one image per frame. PNG keeps 1 (grey), 2 (grey + alpha), 3 or 4 channels of 8
    or 16 bits, so nothing is padded."""
    texels = np.asarray(texels)
    if texels.dtype.kind == "f":
        raise ValueError("PNG stores 8- or 16-bit integers, not floats")
    d, h, w, c = texels.shape
    return [texels.reshape(d * h, w, c)] if stack else list(texels)


def file_names(stem, layout, layers):
    """The files of one texture of `layers` layers in the layout (what write() writes)."""
    if layout in ("ktx2", "dds"):
        return [f"{stem}.{layout}"]
    if layout == "stack-png":
        return [f"{stem}.png"]
    digits = max(4, len(str(layers - 1)))
    return [f"{stem}_{z:0{digits}d}.png" for z in range(layers)]


def write_png(path, image):
    """An 8/16-bit PNG of an (H, W, C) integer array, channels stored as given."""
    import OpenImageIO as oiio
    h, w, c = image.shape
    spec = oiio.ImageSpec(w, h, c, "uint8" if image.dtype == np.uint8 else "uint16")
    spec.attribute("oiio:UnassociatedAlpha", 1)   # a 2nd/4th channel is data, not coverage
    spec.attribute("oiio:ColorSpace", masks.PNG_COLORSPACE)   # linear data: no colour chunks
    spec.attribute("Software", "stbn")
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), spec):
        raise OSError(f"cannot write {path}: {oiio.geterror()}")
    try:
        if not out.write_image(np.ascontiguousarray(image)):
            raise OSError(f"cannot write {path}: {out.geterror()}")
    finally:
        out.close()


def write(folder, stem, texels, fmt, layout):
    """Write one texture into folder in the layout; returns the file names."""
    folder = pathlib.Path(folder)
    names = file_names(stem, layout, len(texels))
    if layout in ("ktx2", "dds"):
        (folder / names[0]).write_bytes(ktx2_bytes(texels, fmt) if layout == "ktx2" else dds_bytes(texels, fmt))
        return names
    for name, image in zip(names, png_images(texels, stack=layout == "stack-png")):
        write_png(folder / name, image)
    return names
