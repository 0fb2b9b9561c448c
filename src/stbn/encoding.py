"""How mask values become file channels, and how files read back become values: the
one place for both directions (the record's "encoding" text says the same in words).

Scalar kinds: one channel, value = rank / count. Vector kinds: RGBA with the
components and the pdf; integer formats hold signed components as v * 0.5 + 0.5."""
import numpy as np

ENCODING = ("value = rank / count (ranks per frame with ranks=slice, over the volume "
            "with ranks=volume); 8/16-bit files store floor(value * 2^bits)")


FRAME_ORDER = ("4-D mask W x H x D x T: npy shape (T, D, H, W); image frame (and "
               "subimage) k holds the XY slice (z, w) = (k % D, k // D), z fastest")


VECTOR_ENCODING = (
    "RGBA: R, G, B = components 1..3 (unused 0), A = pdf; vector --dim 4 fills RGBA with "
    "its 4 components (constant pdf). png8/png16/tiff16 store floor(v * 2^bits) of "
    "v = component * 0.5 + 0.5 for signed values (component as is for range unit) and "
    "A = pdf / max pdf (1 where the pdf is constant); exr-half/exr-float store raw "
    "components and A = raw pdf (per steradian for directions); npy: float32 "
    "(D, H, W, C) components only")


def encode_scalar(values):
    """File channels (frames, H, W, 1) of scalar values (D, H, W) or, for a 4-D size,
    (T, D, H, W): frame k is the XY slice (k % D, k // D). Also the record's texts."""
    h, w = values.shape[-2:]
    return {"channels": values.reshape(-1, h, w)[..., None], "encoding": ENCODING,
            **({"frame_order": FRAME_ORDER} if values.ndim == 4 else {})}


NVIDIA_ENCODING = (
    "NVIDIA's STBN pack (names nvidia): RGBA 8-bit, R, G, B = floor(c * 256) of "
    "c = component * 0.5 + 0.5 (unused 0), A = floor(a * 256) of a = (pdf - least pdf) / "
    "(largest pdf - least pdf) over the mask (1 where the pdf is constant), clipped to 255")


def encode_vector(values, pdf, pdf_max, signed, fmt, nvidia=False):
    """(D, H, W, 4) file channels of vector values (D, H, W, C) and their pdf (D, H, W);
    nvidia: the channels of NVIDIA's pack (signed, 1-3 components, png8)."""
    c = values.shape[-1]
    integer = fmt in ("png8", "png16", "tiff16")
    comps = values * 0.5 + 0.5 if integer and signed else values
    if c == 4:
        return {"channels": comps, "encoding": VECTOR_ENCODING}
    rgba = np.zeros(values.shape[:3] + (4,))
    rgba[..., :c] = comps
    if nvidia:
        lo, hi = pdf.min(), pdf.max()
        rgba[..., 3] = 1.0 if hi == lo else (pdf - lo) / (hi - lo)
        return {"channels": rgba, "encoding": NVIDIA_ENCODING}
    if integer and signed:
        rgba[..., c:3] = 0.5                      # an unused component reads as 0
    rgba[..., 3] = pdf / pdf_max if integer else pdf
    return {"channels": rgba, "encoding": VECTOR_ENCODING}


def decode_vector(mask, fmt, components, signed):
    """Components (D, H, W, C) of a vector mask read back from its files."""
    if fmt == "npy":
        return mask
    v = np.asarray(mask).reshape(mask.shape[:3] + (-1,))[..., :components]
    return v * 2.0 - 1.0 if signed and fmt in ("png8", "png16", "tiff16") else v


def decode_pdf(mask, fmt, components):
    """The pdf (D, H, W) of each texel of a vector mask read back from its files: the
    EXR formats keep it raw in A (integer formats keep pdf / max pdf, npy none)."""
    if not fmt.startswith("exr") or components == 4:
        raise ValueError(f"a {fmt} mask with {components} components keeps no raw pdf")
    return np.asarray(mask)[..., 3]
