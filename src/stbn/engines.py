"""The engines behind the kinds of stbn.kinds: void and cluster for scalar masks (with
the filter loss's energy and swaps when filters are given), and the swap optimiser for
vector kinds. Each takes a normalised spec and returns the values (for vector kinds
also each texel's pdf) and the engine's facts; stbn.generate encodes and writes them."""
import time

import numpy as np

from stbn import analysis, masks


def slice_ranks(volume_ranks):
    """Each frame's pixels ranked 0..H*W-1 in the order of their volume ranks.

    A frame's ranks are distinct, so every sort gives the same order: NumPy's default
    (SIMD) one, 2.3x faster than a stable sort (3.3 -> 1.3 s at 512x512x128)."""
    d, h, w = volume_ranks.shape
    flat = volume_ranks.reshape(d, h * w)
    order = np.argsort(flat, axis=1)
    ranks = np.empty_like(flat)
    np.put_along_axis(ranks, order, np.broadcast_to(np.arange(h * w, dtype=flat.dtype), flat.shape), axis=1)
    return ranks.reshape(d, h, w)


def scalar_engine(spec, device=None, progress=None, report=False):
    """Values in [0, 1): (D, H, W), or (T, D, H, W) for a 4-D size, and the engine's
    facts. With filters, the void-and-cluster ranks are the start of filter_swaps."""
    from stbn.kernels.void_and_cluster import void_and_cluster_ranks
    t0 = time.perf_counter()
    filtered = has_filters(spec) and loss_weighs_pairs(spec)     # 3-D only (kinds.py)
    if spec.get("time") == "stratified":
        from stbn.stratified import stratified_ranks
        ranks, facts = stratified_ranks(spec, device, progress)
    else:
        ranks, facts = void_and_cluster_ranks(
            spec["size"], spec["sigma_xy"], spec["sigma_z"], spec["density"], spec["seed"],
            device=device, progress=progress,
            taps=filter_energy(spec) if filtered else None,
            sigma_w=spec.get("sigma_w"), axes=spec.get("axes"))
    h, w = ranks.shape[-2:]
    count = h * w if spec["ranks"] == "slice" else ranks.size
    if spec["ranks"] == "slice":       # every XY slice, also of a 4-D mask
        ranks = slice_ranks(ranks.reshape(-1, h, w)).reshape(ranks.shape)
    if filtered:
        start_facts = {k: v for k, v in facts.items() if k != "device"}
        ranks, chosen = _filter_start(spec, ranks, device, progress)
        t_start = time.perf_counter() - t0
        ranks, facts = filter_swaps(spec, ranks.reshape(-1, 1), ranks.reshape(-1), count - 1,
                                    t_start, device, progress,
                                    lambda ids: ids.reshape(ranks.shape) / float(count), report)
        ranks = ranks.reshape(spec["size"][::-1])
        facts["void_and_cluster"] = start_facts
        facts["start"] = chosen
    values = ranks / float(count)
    values = masks.below_one(values, spec["format"], out=values)   # exr-half would round to 1.0
    return {"values": values, **facts}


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


def loss_sees_space(spec):
    """Whether the filter loss weighs any pair of pixels of one frame at different
    places. One that does not (filter_xy none, separate:0) cannot tell a blue frame
    from a ramp (64x64x16 ema:0.1 gave lf_xy 0.139, white noise 0.047, and 2.35x plain
    STBN's error under that very pair): scalar starts then add STBN's spatial energy
    (filter_loss.energy_taps), vector kinds start from their plain STBN swaps."""
    from stbn.kernels import filter_loss
    dx, dy, _, _ = filter_loss.loss_taps(spec["size"], spec["filter_xy"], spec["filter_z"], spec["combine"])
    return bool((dx != 0).any() or (dy != 0).any())


def _filter_start(spec, ranks, device, progress):
    """The swaps' start of a filter-adapted scalar mask: of the void-and-cluster ranks
    made with the loss's energy and those of plain STBN (same seed, same ranking), the
    one with the lower loss (exact integers; the loss's own start on a tie). Swaps
    only lower the loss (filter_swaps), so the mask is never worse than plain STBN
    under its own filters' loss. Returns (ranks, "filter energy" or "plain STBN")."""
    from stbn.kernels import filter_loss
    from stbn.kernels.swap_optimizer import start_energy
    from stbn.kernels.void_and_cluster import void_and_cluster_ranks
    plain, _ = void_and_cluster_ranks(spec["size"], spec["sigma_xy"], spec["sigma_z"],
                                      spec["density"], spec["seed"], device=device,
                                      progress=progress)
    if spec["ranks"] == "slice":
        plain = slice_ranks(plain)
    top = (ranks.shape[-1] * ranks.shape[-2] if spec["ranks"] == "slice" else ranks.size) - 1
    problem = filter_loss.scalar_problem(spec, top)
    own, other = (start_energy(problem, r.reshape(-1, 1) >> problem.shift, device)
                  for r in (ranks, plain))
    return (ranks, "filter energy") if own <= other else (plain, "plain STBN")


def filter_energy(spec):
    """Void-and-cluster taps of the spec's filter loss, or None (the STBN Gaussians)."""
    from stbn.kernels import filter_loss
    if not loss_weighs_pairs(spec):
        return None
    return filter_loss.energy_taps(spec["size"], spec["filter_xy"], spec["filter_z"], spec["combine"],
                                   spec["sigma_xy"])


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
    start = np.ascontiguousarray(ids, dtype=np.int32)
    _, ids, facts = optimise(problem, np.ascontiguousarray(values, dtype=np.int32), start,
                             spec["seed"], 0 if spent else spec["iterations"], budget, device,
                             progress, figures if report else None)
    if facts["energy"] > facts["checkpoints"][0]["energy"]:
        # Swaps accepted together may interact through the taps that accept leaves
        # unchecked (CHECK_TAPS): never end above the start.
        ids, facts["kept_start"] = start, True
    if spent:
        facts["stopped"] = "time_budget"
    facts["timings"]["start"] = t_start
    facts["loss"] = {"filter_xy": spec["filter_xy"], "filter_z": spec["filter_z"],
                     "combine": spec["combine"], "cut_xy": filter_loss.CUT, "cut_reach_xy": filter_loss.CUT_REACH,
                     "reach_xy": filter_loss.REACH_XY,
                     "reach_z": filter_loss.REACH_Z, "check_taps": problem.check}
    facts["identity"] = IDENTITY
    return ids, facts


def _curve_start(spec, draw, device, progress):
    """Start ids (D, H*W) from k independent scalar STBN masks (curves.curve_start).
    Their sigmas are the vector energy's (sigma_i is exp(-d^2 / sigma_i^2), the scalar
    engine's exp(-d^2 / 2 sigma^2)); both engines are deterministic, so is the start."""
    from stbn.curves import curve_start
    from stbn.kernels.void_and_cluster import void_and_cluster_ranks
    from stbn.kinds import KINDS
    from stbn.rng import STREAMS, random_bits
    k = KINDS[spec["kind"]].parameters(spec)
    seeds = [spec["seed"]] + [int(b >> 1) for b in random_bits(spec["seed"], STREAMS["mask_seeds"], k - 1)]
    sigma = spec["sigma_i"] / 2 ** 0.5
    masks = [slice_ranks(void_and_cluster_ranks(spec["size"], sigma, sigma, 0.1, s,
                                                device=device, progress=progress)[0])
             for s in seeds]
    return curve_start(spec, draw.values, masks)


def vector_engine(spec, device=None, progress=None, report=False):
    """Swap-optimised vector values (D, H, W, C) of a vector kind, each texel's pdf
    (D, H, W) and the distribution's largest pdf, and the facts."""
    from stbn import distributions
    from stbn.kernels.swap_optimizer import optimise
    from stbn.kinds import KINDS
    from stbn.kernels.swap_optimizer_reference import Problem, to_fixed
    t0 = time.perf_counter()
    w, h, d = spec["size"]
    start, draw, order = distributions.white(spec)
    c = start.shape[-1]
    problem = Problem(spec["size"], c, spec["sigma_i"], spec["sigma_s"],
                      None if spec["exponent"] == "auto" else spec["exponent"],
                      spec["distance"], spec["temporal_weight"], spec.get("tap_cut"))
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

    filtered = loss_weighs_pairs(spec)
    plain_facts = None
    if not filtered or not loss_sees_space(spec):
        # The kind's own STBN swaps: the mask, or the start of a loss that does not see
        # space (a temporal filter alone), which would otherwise leave the curve
        # start's blue frames to erode. The time budget covers the start as well.
        budget = max(spec["time_budget"] - t_start, 1e-9) if spec["time_budget"] else 0.0
        fixed, ids, facts = optimise(problem, to_fixed(start.reshape(-1, c)), order.reshape(-1),
                                     spec["seed"], spec["iterations"], budget, device,
                                     progress, figures if report else None)
        start, order, plain_facts = fixed, ids, facts
        if filtered:      # the filter swaps' start: the curve start and these swaps
            t_start = time.perf_counter() - t0 - t_draw
    else:
        start = to_fixed(start.reshape(-1, c))
    if filtered:
        ids, facts = filter_swaps(spec, start, order.reshape(-1), None, t_start, device,
                                  progress, samples, report)
        if plain_facts is not None:
            facts["start"] = "plain STBN"
            facts["plain"] = {k: v for k, v in plain_facts.items() if k not in ("device", "checkpoints")}
    values = samples(ids)
    if not KINDS[spec["kind"]].signed(spec):    # [0, 1) also after float32 / half rounding
        values = masks.below_one(values, spec["format"])
    pdf = np.take_along_axis(draw.pdf, ids.reshape(d, h * w).astype(np.int64), axis=1)
    facts["timings"]["draw"] = t_draw
    facts["timings"]["start"] = t_start
    facts["identity"] = IDENTITY
    return {"values": values, "pdf": pdf.reshape(d, h, w), "pdf_max": draw.pdf_max, **facts}
