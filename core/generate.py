"""From a mask spec to a finished output folder: engine, encoding, figures, mask.json.

The CLI and the service both come through generate(), so a mask made either way has
the same files, the same bytes and the same record.
"""
import hashlib
import shutil
import time

import numpy as np

import stbn
from stbn import analysis, masks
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


def scalar_engine(spec, device=None, progress=None):
    """Values (D, H, W, 1) in [0, 1), the npy array, and the engine's facts."""
    from stbn.kernels.void_and_cluster import void_and_cluster_ranks
    ranks, facts = void_and_cluster_ranks(
        spec["size"], spec["sigma_xy"], spec["sigma_z"], spec["density"], spec["seed"],
        device=device, progress=progress)
    if spec["ranks"] == "slice":
        values = slice_ranks(ranks) / float(ranks.shape[1] * ranks.shape[2])
    else:
        values = ranks / float(ranks.size)
    return {"channels": values[..., None], "values": values, "encoding": ENCODING, **facts}


# kind -> engine(spec, device, progress) returning channels, values, encoding, facts.
ENGINES = {"scalar": scalar_engine}


def _file_entry(folder, name):
    data = (folder / name).read_bytes()
    return {"name": name, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def generate(raw_spec, out_dir, device=None, progress=None):
    """Make the mask of raw_spec and publish it at out_dir; returns its record.

    progress(phase, done, total) is forwarded from the engine; the last phases are
    "analysis" and "writing".
    """
    spec = normalize(raw_spec)
    progress = progress or (lambda phase, done, total: None)
    t0 = time.perf_counter()
    result = ENGINES[spec["kind"]](spec, device=device, progress=progress)
    timings = dict(result.pop("timings"))
    timings["engine_wall"] = time.perf_counter() - t0

    progress("analysis", 0, 1)
    t1 = time.perf_counter()
    quality = analysis.quality(result["values"])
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
        "device": result.pop("device"),
        "engine": result,
        "timings": timings,
        "quality": quality,
        "files": [_file_entry(folder, n) for n in names],
    }
