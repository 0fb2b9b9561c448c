"""From a mask spec to a finished output folder: engine, encoding, figures, mask.json.

The CLI and the service both come through generate(), so a mask made either way has
the same files, the same bytes and the same record.
"""
import hashlib
import shutil
import time

import numpy as np

import stbn
from stbn import analysis, baselines, masks
from stbn.spec import normalize, spec_key

ENCODING = ("value = rank / count (ranks per frame with ranks=slice, over the volume "
            "with ranks=volume); 8/16-bit files store floor(value * 2^bits)")


def slice_ranks(volume_ranks):
    """Each frame's pixels ranked 0..H*W-1 in the order of their volume ranks."""
    d, h, w = volume_ranks.shape
    flat = volume_ranks.reshape(d, h * w)
    order = np.argsort(flat, axis=1, kind="stable")
    ranks = np.empty_like(flat)
    np.put_along_axis(ranks, order, np.broadcast_to(np.arange(h * w, dtype=flat.dtype), flat.shape), axis=1)
    return ranks.reshape(d, h, w)


def scalar_engine(spec, device=None, progress=None, report=False):
    """File channels (frames, H, W, 1) in [0, 1), the npy array (D, H, W), or
    (T, D, H, W) for a 4-D size, and the engine's facts. With filters, the
    void-and-cluster ranks are the start of filter_swaps."""
    from stbn.kernels.void_and_cluster import void_and_cluster_ranks
    t0 = time.perf_counter()
    filtered = has_filters(spec) and loss_weighs_pairs(spec)     # 3-D only (spec.py)
    if spec.get("time") == "stratified":
        from stbn.stratified import stratified_ranks
        ranks, facts = stratified_ranks(spec, device, progress)
    else:
        ranks, facts = void_and_cluster_ranks(
            spec["size"], spec["sigma_xy"], spec["sigma_z"], spec["density"], spec["seed"],
            device=device, progress=progress, taps=filter_energy(spec) if filtered else None,
            sigma_w=spec.get("sigma_w"), axes=spec.get("axes"))
    h, w = ranks.shape[-2:]
    count = h * w if spec["ranks"] == "slice" else ranks.size
    if spec["ranks"] == "slice":       # every XY slice, also of a 4-D mask
        ranks = slice_ranks(ranks.reshape(-1, h, w)).reshape(ranks.shape)
    if filtered:
        t_start = time.perf_counter() - t0
        start_facts = {k: v for k, v in facts.items() if k != "device"}
        ranks, facts = filter_swaps(spec, ranks.reshape(-1, 1), ranks.reshape(-1), count - 1,
                                    t_start, device, progress,
                                    lambda ids: ids.reshape(ranks.shape) / float(count), report)
        ranks = ranks.reshape(spec["size"][::-1])
        facts["void_and_cluster"] = start_facts
    values = ranks / float(count)
    values = masks.below_one(values, spec["format"], out=values)   # exr-half would round to 1.0
    if values.ndim == 4:
        facts["frame_order"] = FRAME_ORDER
    return {"channels": values.reshape(-1, h, w)[..., None], "values": values,
            "encoding": ENCODING, **facts}


FRAME_ORDER = ("4-D mask W x H x D x T: npy shape (T, D, H, W); image frame (and "
               "subimage) k holds the XY slice (z, w) = (k % D, k // D), z fastest")


IDENTITY = ("the spec fixes the bytes, unless time_budget > 0: then they depend on the "
            "machine's speed (steps records the steps done)")


def has_filters(spec):
    return spec["filter_xy"] != "none" or spec["filter_z"] != "none"


def loss_weighs_pairs(spec):
    """Whether the spec's filters weigh any pair of voxels. Identity filters (box:1,
    none) or a zero share weigh none: every arrangement is then as good, and the
    kind's own STBN engine runs (void and cluster would otherwise break all its ties
    by index, a gradient)."""
    from stbn.kernels import filter_loss
    taps = filter_loss.loss_taps(spec["size"], spec["filter_xy"], spec["filter_z"], spec["combine"])
    return has_filters(spec) and len(taps[3]) > 0


def filter_energy(spec):
    """Void-and-cluster taps of the spec's filter loss, or None (the STBN Gaussians)."""
    from stbn.kernels import filter_loss
    if not loss_weighs_pairs(spec):
        return None
    return filter_loss.energy_taps(spec["size"], spec["filter_xy"], spec["filter_z"], spec["combine"])


def filter_swaps(spec, values, ids, top, t_start, device, progress, mask_of, report):
    """Swap-optimise a start for the spec's filter loss (kernels/filter_loss.py).

    values: (N, C) int32 (scalar ranks 0..top, or fixed-point vectors with top None);
    ids: what each voxel carries along (returned permuted); mask_of(ids): the float
    mask, for the figures at checkpoints when report is set. The time budget covers
    the start (t_start seconds) as well as the swaps. Returns (ids, facts)."""
    from stbn.kernels import filter_loss
    from stbn.kernels.swap_optimizer import optimise
    if top is None:
        problem = filter_loss.vector_problem(spec, values.shape[1])
    else:
        problem = filter_loss.scalar_problem(spec, top)
        values = values >> problem.shift

    fast = (spec["filter_xy"], spec["filter_z"]) == (analysis.FILTER_XY, analysis.FILTER_Z)

    def figures(state_ids):
        mask = mask_of(state_ids)
        own = float(analysis.temporal_error(mask, spec["filter_xy"], spec["filter_z"])[-1])
        return {"fast_error_last": own if fast else float(analysis.fast_temporal_error(mask)[-1]),
                "error_last": own, "lf_xy": analysis.lf_xy(mask), "lf_z": analysis.lf_z(mask)}

    budget = max(spec["time_budget"] - t_start, 1e-9) if spec["time_budget"] else 0.0
    spent = spec["time_budget"] and t_start >= spec["time_budget"]    # by the start alone
    _, ids, facts = optimise(problem, np.ascontiguousarray(values, dtype=np.int32),
                             np.ascontiguousarray(ids, dtype=np.int32), spec["seed"],
                             0 if spent else spec["iterations"], budget, device, progress,
                             figures if report else None)
    if spent:
        facts["stopped"] = "time_budget"
    facts["timings"]["start"] = t_start
    facts["loss"] = {"filter_xy": spec["filter_xy"], "filter_z": spec["filter_z"],
                     "combine": spec["combine"], "reach_xy": filter_loss.REACH_XY,
                     "reach_z": filter_loss.REACH_Z, "check_taps": problem.check}
    facts["identity"] = IDENTITY
    return ids, facts


VECTOR_ENCODING = (
    "RGBA: R, G, B = components 1..3 (unused 0), A = pdf; vector --dim 4 fills RGBA with "
    "its 4 components (constant pdf). png8/png16/tiff16 store floor(v * 2^bits) of "
    "v = component * 0.5 + 0.5 for signed values (component as is for range unit) and "
    "A = pdf / max pdf (1 where the pdf is constant); exr-half/exr-float store raw "
    "components and A = raw pdf (per steradian for directions); npy: float32 "
    "(D, H, W, C) components only")


def vector_channels(values, pdf, draw, fmt):
    """(D, H, W, 4) file channels of vector values (D, H, W, C) and their pdf."""
    c = values.shape[-1]
    integer = fmt in ("png8", "png16", "tiff16")
    comps = values * 0.5 + 0.5 if integer and draw.signed else values
    if c == 4:
        return comps
    rgba = np.zeros(values.shape[:3] + (4,))
    rgba[..., :c] = comps
    if integer and draw.signed:
        rgba[..., c:3] = 0.5                      # an unused component reads as 0
    rgba[..., 3] = pdf / draw.pdf_max if integer else pdf
    return rgba


def decode_vector(spec, mask):
    """Components (D, H, W, C) of a vector mask read back from its files."""
    from stbn.distributions import components
    if spec["format"] == "npy":
        return mask
    c = components(spec)
    v = np.asarray(mask).reshape(mask.shape[:3] + (-1,))[..., :c]
    signed = not (spec["kind"] == "vector" and spec["range"] == "unit")
    return v * 2.0 - 1.0 if signed and spec["format"] in ("png8", "png16", "tiff16") else v


def decode_pdf(spec, mask):
    """The pdf (D, H, W) of each texel of a vector mask read back from its files: the
    EXR formats keep it raw in A (integer formats keep pdf / max pdf, npy none)."""
    from stbn.distributions import components
    if not spec["format"].startswith("exr") or components(spec) == 4:
        raise ValueError(f"a {spec['format']} mask of {spec['kind']} keeps no raw pdf")
    return np.asarray(mask)[..., 3]


def _curve_start(spec, draw, device, progress):
    """Start ids (D, H*W) from k independent scalar STBN masks (curves.curve_start).
    Their sigmas are the vector energy's (sigma_i is exp(-d^2 / sigma_i^2), the scalar
    engine's exp(-d^2 / 2 sigma^2)); both engines are deterministic, so is the start."""
    from stbn.curves import curve_start, parameters
    from stbn.kernels.void_and_cluster import void_and_cluster_ranks
    from stbn.rng import STREAMS, random_bits
    k = parameters(spec)
    seeds = [spec["seed"]] + [int(b >> 1) for b in random_bits(spec["seed"], STREAMS["mask_seeds"], k - 1)]
    sigma = spec["sigma_i"] / 2 ** 0.5
    masks = [slice_ranks(void_and_cluster_ranks(spec["size"], sigma, sigma, 0.1, s,
                                                device=device, progress=progress)[0])
             for s in seeds]
    return curve_start(spec, draw.values, masks)


def vector_engine(spec, device=None, progress=None, report=False):
    """Swap-optimised vector values (D, H, W, C) of a vector kind, and the facts."""
    from stbn import distributions
    from stbn.kernels.swap_optimizer import optimise
    from stbn.kernels.swap_optimizer_reference import Problem, to_fixed
    t0 = time.perf_counter()
    w, h, d = spec["size"]
    start, draw, order = distributions.white(spec)
    c = start.shape[-1]
    problem = Problem(spec["size"], c, spec["sigma_i"], spec["sigma_s"],
                      None if spec["exponent"] == "auto" else spec["exponent"],
                      spec["distance"], spec["temporal_weight"])
    t_draw = time.perf_counter() - t0
    if spec["start"] == "curve":
        order = _curve_start(spec, draw, device, progress)
        start = np.take_along_axis(draw.values, order[..., None], axis=1)
    t_start = time.perf_counter() - t0 - t_draw
    samples = lambda ids: np.take_along_axis(  # noqa: E731
        draw.values, ids.reshape(d, h * w, 1).astype(np.int64), axis=1).reshape(d, h, w, c)

    def figures(ids):
        v = samples(ids)
        return {"fast_error_last": float(analysis.fast_temporal_error(v)[-1]),
                "lf_xy": analysis.lf_xy(v), "lf_z": analysis.lf_z(v)}

    if loss_weighs_pairs(spec):
        ids, facts = filter_swaps(spec, to_fixed(start.reshape(-1, c)), order.reshape(-1), None,
                                  t_start, device, progress, samples, report)
    else:
        # The time budget covers the start as well as the swaps.
        budget = max(spec["time_budget"] - t_start, 1e-9) if spec["time_budget"] else 0.0
        _, ids, facts = optimise(problem, to_fixed(start.reshape(-1, c)), order.reshape(-1),
                                 spec["seed"], spec["iterations"], budget, device,
                                 progress, figures if report else None)
    values = samples(ids)
    if not draw.signed:         # [0, 1) also after float32 / half rounding
        values = masks.below_one(values, spec["format"])
    pdf = np.take_along_axis(draw.pdf, ids.reshape(d, h * w).astype(np.int64), axis=1)
    facts["timings"]["draw"] = t_draw
    facts["timings"]["start"] = t_start
    facts["identity"] = IDENTITY
    return {"channels": vector_channels(values, pdf.reshape(d, h, w), draw, spec["format"]),
            "values": values, "encoding": VECTOR_ENCODING, **facts}


# kind -> engine(spec, device, progress[, report]) returning channels, values,
# encoding, facts. report=True asks for quality figures at checkpoints.
ENGINES = {"scalar": scalar_engine, "vector": vector_engine, "unitvec": vector_engine,
           "hemisphere": vector_engine, "cosine": vector_engine, "envmap": vector_engine,
           **{k: baselines.baseline_engine for k in ("white", "bn2d", "bn2d-golden")}}


def _file_entry(folder, name):
    data = (folder / name).read_bytes()
    return {"name": name, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def generate(raw_spec, out_dir, device=None, progress=None, report=False):
    """Make the mask of raw_spec and publish it at out_dir; returns its record.

    progress(phase, done, total) is forwarded from the engine; the last phases are
    "analysis" and "writing". report: engines that optimise add quality figures at
    their checkpoints (record["engine"]["checkpoints"]).
    """
    spec = normalize(raw_spec)
    progress = progress or (lambda phase, done, total: None)
    t0 = time.perf_counter()
    options = {"report": True} if report and (spec["kind"] != "scalar" or has_filters(spec)) else {}
    result = ENGINES[spec["kind"]](spec, device=device, progress=progress, **options)
    timings = dict(result.pop("timings"))
    timings["engine_wall"] = time.perf_counter() - t0

    progress("analysis", 0, 1)
    t1 = time.perf_counter()
    quality = (analysis.quality_4d(result["values"]) if len(spec["size"]) == 4
               else analysis.quality(result["values"]))
    filtered = None
    if has_filters(spec):          # the error under the filters the mask was made for
        if (spec["filter_xy"], spec["filter_z"]) == (analysis.FILTER_XY, analysis.FILTER_Z):
            filtered = {"filter_xy": spec["filter_xy"], "filter_z": spec["filter_z"],
                        "error_last": quality["fast_error_last"], "error": quality["fast_error"]}
        else:
            filtered = analysis.filtered_error(result["values"], spec["filter_xy"], spec["filter_z"])
    timings["analysis"] = time.perf_counter() - t1
    progress("analysis", 1, 1)

    progress("writing", 0, 1)
    t2 = time.perf_counter()
    staging = masks.staging_dir(out_dir)
    try:
        names = masks.write_files(staging, result.pop("channels"), spec["format"],
                                  spec["layout"], npy_values=result.pop("values"))
        timings["writing"] = time.perf_counter() - t2
        record = _record(spec, result, timings, quality, staging, names)
        if filtered:
            record["filtered_error"] = filtered
        masks.write_json(staging / "mask.json", record)
        masks.publish(staging, out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)   # nothing half-written is left
        raise
    progress("writing", 1, 1)
    return record


def _record(spec, result, timings, quality, folder, names):
    return {
        "spec": spec,
        "key": spec_key(spec),
        "engine_version": stbn.ENGINE_VERSION,
        "stbn_version": stbn.__version__,
        "encoding": result.pop("encoding"),
        **({"frame_order": result.pop("frame_order")} if "frame_order" in result else {}),
        "device": result.pop("device"),
        "engine": result,
        "timings": timings,
        "quality": quality,
        "files": [_file_entry(folder, n) for n in names],
    }
