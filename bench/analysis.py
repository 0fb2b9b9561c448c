"""Analysis benchmark, two tables.

1. Cost against size: the figures `stbn generate` reports (analysis.quality: lf_xy,
   lf_z, histogram deviation and FAST's temporal error) of white noise from 64x64x64
   to 512x512x128, with the time per voxel and the memory above the loaded mask: both
   should stay flat (work in bands of rows, linear in voxels).
2. The temporal error curve at 128x128x64 under several filter pairs.

Each row is a fresh process that loads a mask and runs once after a warm-up on a
tiny mask (so kernel builds are not counted), with its own peak RSS and CPU time (all
PoCL threads: steadier than wall time on a shared machine). Masks: our scalar STBN
(`stbn generate scalar`), white noise, and white unit vectors (the vector path).
Usage: python bench/analysis.py [--quick] [--sizes | --pairs] [--before PYTHON]
(--before: also table 1 by another interpreter, e.g. a venv of an older commit).
"""
import json
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from results import table, write_section  # noqa: E402

PAIRS = [("gauss:1.3435", "ema:0.1"), ("box:3", "ema:0.1"), ("binomial:5", "box:5"),
         ("gauss:1.3435", "gauss:1.3435"), ("none", "ema:0.1"), ("box:255", "none"),
         ("gauss:1.3435", "box:255")]
VECTOR_PAIRS = [("gauss:1.3435", "ema:0.1"), ("box:3", "box:5")]


def high_water_mib():
    """This process's peak resident memory since its exec (VmHWM): ru_maxrss would
    also count the forked parent's pages before the exec."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmHWM")) / 1024.0


def one(path, filter_xy, filter_z):
    """Child process: time one curve, print JSON."""
    import numpy as np
    from stbn import analysis
    mask = np.load(path)
    analysis.temporal_error(mask[:2, :4, :4], filter_xy, filter_z)        # build kernels
    start, cpu = time.perf_counter(), time.process_time()
    curve = analysis.temporal_error(mask, filter_xy, filter_z)
    print(json.dumps({"seconds": time.perf_counter() - start, "cpu": time.process_time() - cpu,
                      "last": float(curve[-1]), "hwm": high_water_mib()}))


def one_quality(path):
    """Child process: time analysis.quality once, print JSON with the resident memory it
    added at its peak (sampled every 2 ms: ru_maxrss would keep earlier peaks)."""
    import threading
    import numpy as np
    from stbn import analysis
    mask = np.load(path)
    analysis.quality(mask[:2, :4, :4])                                     # build kernels
    page, peak, done = os.sysconf("SC_PAGE_SIZE") / 2 ** 20, [0.0], threading.Event()

    def resident():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * page

    def sample():
        while not done.wait(0.002):
            peak[0] = max(peak[0], resident())
    before = resident()
    sampler = threading.Thread(target=sample)
    sampler.start()
    start, cpu = time.perf_counter(), time.process_time()
    q = analysis.quality(mask)
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    done.set()
    sampler.join()
    print(json.dumps({"seconds": seconds, "cpu": cpu, "added": max(peak[0], resident()) - before,
                      "mask": mask.nbytes / 2 ** 20, "hwm": high_water_mib(),
                      **{k: q[k] for k in ("lf_xy", "lf_z", "fast_error_last", "histogram_deviation")}}))


SIZES = [(64, 64, 64), (128, 128, 64), (256, 256, 64), (512, 512, 64), (512, 512, 128)]


def _label(python):
    """'stbn REV' of the checkout another interpreter imports stbn from."""
    where = subprocess.run([python, "-c", "import os, stbn; print(os.path.dirname(stbn.__file__))"],
                           capture_output=True, text=True, check=True).stdout.strip()
    rev = subprocess.run(["git", "-C", where, "rev-parse", "--short", "HEAD"],
                         capture_output=True, text=True).stdout.strip()
    return f"stbn {rev or where}"


def sizes(quick, before=None):
    """Table 1: analysis.quality of white noise against size; with `before` (the
    python of a venv that holds an older stbn), its rows beside ours, run alternately."""
    import numpy as np
    from stbn import analysis
    rows = []
    codes = [("this commit", sys.executable)] + ([(_label(before), before)] if before else [])
    with tempfile.TemporaryDirectory() as tmp:
        for size in SIZES[:2] if quick else SIZES:
            path = os.path.join(tmp, "white.npy")
            np.save(path, analysis.white_noise(size))
            voxels = int(np.prod(size))
            for code, python in codes:
                result = run(path, mode="--one-quality", python=python)
                rows.append(["x".join(map(str, size)), code, f"{voxels / 1e6:.2f}",
                             f"{result['seconds']:.2f}", f"{result['cpu']:.2f}",
                             f"{result['cpu'] / voxels * 1e9:.0f}", f"{result['mask']:.0f}",
                             f"{result['added']:.0f}", f"{result['hwm']:.0f}", repr(result["lf_xy"]),
                             repr(result["lf_z"]), repr(result["fast_error_last"])])
                print(" | ".join(rows[-1]), flush=True)
    body = table(["white noise", "code", "Mvoxels", "analysis s", "CPU s (all threads)",
                  "CPU ns / voxel", "mask MiB (float64)", "analysis peak MiB (above its start)",
                  "process peak RSS MiB", "lf_xy",
                  "lf_z", "FAST error @ last"], rows)
    note = ("The figures `stbn generate` writes into mask.json (lf_xy, lf_z, histogram "
            "deviation, FAST's temporal error), once per process after a warm-up. CPU ns per "
            "voxel flat: cost linear in voxels; analysis peak (resident memory the analysis adds, "
            "sampled) flat: it works in bands of rows and chunks of slices. Figures printed in "
            "full: rows of one size must agree to the last digit.")
    write_section("analysis-size", "Analysis cost against size (`analysis.quality`, white noise)",
                  note + "\n\n" + body)


def run(path, filter_xy=None, filter_z=None, mode="--one", python=sys.executable):
    args = [path] if filter_xy is None else [path, filter_xy, filter_z]
    proc = subprocess.Popen([python, __file__, mode, *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _, status, _ = os.wait4(proc.pid, 0)
    if status != 0:
        raise SystemExit(f"{path} {filter_xy} {filter_z} failed: {proc.stderr.read().decode()}")
    return json.loads(proc.stdout.read())


def pairs(quick):
    """Table 2: the temporal error under filter pairs at 128x128x64."""
    import numpy as np
    from stbn import analysis
    size = (64, 64, 32) if quick else (128, 128, 64)
    w, h, d = size
    text = "x".join(map(str, size))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-m", "stbn.client.cli", "generate", "scalar", "--size",
                        text, "--format", "npy", "-o", os.path.join(tmp, "stbn"), "--quiet"],
                       check=True, capture_output=True)
        masks = {"scalar STBN": os.path.join(tmp, "stbn", "mask.npy"),
                 "white": os.path.join(tmp, "white.npy"), "white unit vec3": os.path.join(tmp, "u.npy")}
        np.save(masks["white"], analysis.white_noise(size))
        u = np.random.default_rng(0).normal(size=(d, h, w, 3))
        np.save(masks["white unit vec3"], u / np.linalg.norm(u, axis=-1, keepdims=True))
        for name, pairs in (("scalar STBN", PAIRS), ("white", PAIRS), ("white unit vec3", VECTOR_PAIRS)):
            for filter_xy, filter_z in pairs:
                result = run(masks[name], filter_xy, filter_z)
                rows.append([f"{text} {name}", filter_xy, filter_z, f"{result['seconds']:.2f}", f"{result['cpu']:.2f}",
                             f"{result['hwm']:.0f}", f"{result['last']:.3e}"])
                print(" | ".join(rows[-1]), flush=True)
    body = table(["mask", "filter_xy", "filter_z", "analysis s", "CPU s (all threads)", "peak RSS MiB",
                  "error @ last frame"], rows)
    write_section("analysis", "Temporal error under filter pairs (`analysis.temporal_error`)", body)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--one"]:
        one(*sys.argv[2:5])
    elif sys.argv[1:2] == ["--one-quality"]:
        one_quality(sys.argv[2])
    else:
        quick = "--quick" in sys.argv
        if "--pairs" not in sys.argv:
            sizes(quick, sys.argv[sys.argv.index("--before") + 1] if "--before" in sys.argv else None)
        if "--sizes" not in sys.argv:
            pairs(quick)
