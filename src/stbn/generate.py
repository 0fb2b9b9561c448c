"""From a normalised spec to a finished output folder: engine, encoding, figures,
mask.json. The CLI and the service both come through generate(), so a mask made either
way has the same files, the same bytes and the same record.
"""
import hashlib
import shutil
import time

import stbn
from stbn import analysis, masks
from stbn.engines import has_filters
from stbn.kinds import KINDS
from stbn.spec import NormalSpec, spec_key


def _file_entry(folder, name):
    data = (folder / name).read_bytes()
    return {"name": name, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def generate(spec, key, out_dir, device=None, progress=None, report=False):
    """Make the mask of a normalised spec (spec.request gives spec and key) and publish
    it at out_dir; returns its record.

    progress(phase, done, total) is forwarded from the engine; the last phases are
    "analysis" and "writing". report: engines that optimise add quality figures at
    their checkpoints (record["engine"]["checkpoints"]).
    """
    if not isinstance(spec, NormalSpec):
        raise TypeError("generate() takes spec.normalize()'s result (use spec.request(raw))")
    if key != spec_key(spec):
        raise ValueError(f"key {key} is not the key of this spec (engine {stbn.ENGINE_VERSION})")
    kind = KINDS[spec["kind"]]
    progress = progress or (lambda phase, done, total: None)
    t0 = time.perf_counter()
    result = kind.run(spec, device=device, progress=progress, report=report)
    timings = dict(result.pop("timings"))
    timings["engine_wall"] = time.perf_counter() - t0

    progress("analysis", 0, 1)
    t1 = time.perf_counter()
    values = result["values"]
    quality = analysis.quality_4d(values) if len(spec["size"]) == 4 else analysis.quality(values)
    filtered = None
    if has_filters(spec):          # the error under the filters the mask was made for
        if (spec["filter_xy"], spec["filter_z"]) == (analysis.FILTER_XY, analysis.FILTER_Z):
            filtered = {"filter_xy": spec["filter_xy"], "filter_z": spec["filter_z"],
                        "error_last": quality["fast_error_last"], "error": quality["fast_error"]}
        else:
            filtered = analysis.filtered_error(values, spec["filter_xy"], spec["filter_z"])
    timings["analysis"] = time.perf_counter() - t1
    progress("analysis", 1, 1)

    progress("writing", 0, 1)
    t2 = time.perf_counter()
    encoded = kind.encode(spec, result)
    for name in ("values", "pdf", "pdf_max"):      # in the files, not the record
        result.pop(name, None)
    staging = masks.staging_dir(out_dir)
    try:
        names = masks.write_files(staging, encoded.pop("channels"), spec["format"], spec["layout"],
                                  npy_values=values, stem=spec.get("names") and masks.nvidia_stem(spec))
        timings["writing"] = time.perf_counter() - t2
        record = _record(spec, key, encoded, result, timings, quality, staging, names)
        if filtered:
            record["filtered_error"] = filtered
        masks.write_json(staging / "mask.json", record)
        masks.publish(staging, out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)   # nothing half-written is left
        raise
    progress("writing", 1, 1)
    return record


def _record(spec, key, encoded, result, timings, quality, folder, names):
    return {
        "spec": spec,
        "key": key,
        "engine_version": stbn.ENGINE_VERSION,
        "stbn_version": stbn.__version__,
        **encoded,                                 # encoding (and frame_order) texts
        "device": result.pop("device"),
        "engine": result,
        "timings": timings,
        "quality": quality,
        "files": [_file_entry(folder, n) for n in names],
    }
