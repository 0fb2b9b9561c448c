"""Analysis benchmark: the temporal error curve at 128x128x64 under several filter pairs.

Each row is a fresh process that loads a mask and computes analysis.temporal_error
once after a warm-up on a tiny mask (so the kernel build is not counted), with its own
peak RSS and CPU time (all PoCL threads: steadier than wall time on a shared machine). Masks: our scalar STBN (`stbn generate scalar`), white noise, and white unit
vectors (the vector path). Usage: python bench/analysis.py [--quick]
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


def one(path, filter_xy, filter_z):
    """Child process: time one curve, print JSON."""
    import numpy as np
    from stbn import analysis
    mask = np.load(path)
    analysis.temporal_error(mask[:2, :4, :4], filter_xy, filter_z)        # build kernels
    start, cpu = time.perf_counter(), time.process_time()
    curve = analysis.temporal_error(mask, filter_xy, filter_z)
    print(json.dumps({"seconds": time.perf_counter() - start, "cpu": time.process_time() - cpu,
                      "last": float(curve[-1])}))


def run(path, filter_xy, filter_z):
    proc = subprocess.Popen([sys.executable, __file__, "--one", path, filter_xy, filter_z],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    if status != 0:
        raise SystemExit(f"{path} {filter_xy} {filter_z} failed: {proc.stderr.read().decode()}")
    return json.loads(proc.stdout.read()), usage.ru_maxrss / 1024.0


def main():
    import numpy as np
    from stbn import analysis
    size = (64, 64, 32) if "--quick" in sys.argv else (128, 128, 64)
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
                result, rss = run(masks[name], filter_xy, filter_z)
                rows.append([f"{text} {name}", filter_xy, filter_z, f"{result['seconds']:.2f}", f"{result['cpu']:.2f}",
                             f"{rss:.0f}", f"{result['last']:.3e}"])
                print(" | ".join(rows[-1]), flush=True)
    body = table(["mask", "filter_xy", "filter_z", "analysis s", "CPU s (all threads)", "peak RSS MiB",
                  "error @ last frame"], rows)
    write_section("analysis", "Temporal error under filter pairs (`analysis.temporal_error`)", body)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--one"]:
        one(*sys.argv[2:5])
    else:
        main()
