"""4-D and stratified scalar masks (issue 11): `stbn generate scalar` as users run it.

Each row is a fresh process timed from outside (wall and CPU), with its peak RSS; quality
figures come from the mask.json it wrote. Stratified rows stand beside plain STBN of the
same size (issue 11's target: lf_xy within 1.5x of plain), and are checked here: every
frame an exact permutation, every pixel's D values one in each of the D strata.
With --sdk PATH (the NVIDIA SDK's ScalarApp, built from its public repository) its 4-D
runs are timed in the same session. Its ScalarApp generates 4-D masks but then crashes
writing them (its writer sizes the output for W = 1 and reads past it), so it gives a
run time (until the crash, after generation) but no mask to score.
With --sdk-sizes A,B only those 4-D sizes run the SDK (its 128x128x32x4 2x1x1 run takes
17 min on a quiet 2-core machine, far longer on a shared one).
Usage: python bench/fourd.py [--quick] [--sdk PATH [--sdk-sizes 64x64x16x4,...]]
"""
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import numpy as np  # noqa: E402
from results import generate, table, write_section  # noqa: E402

from stbn import analysis  # noqa: E402
from stbn.stratified import strata  # noqa: E402


def timed(cmd, cwd=None):
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=cwd)
    _, status, usage = os.wait4(proc.pid, 0)
    return time.perf_counter() - start, status, usage.ru_maxrss / 1024.0, proc.stderr.read().decode()


def ours(size, *extra):
    wall, usage, record, values = generate("scalar", size, *extra)
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024.0, record, values


def exact_strata(values):
    """'yes' if every frame is a permutation and every pixel hits each stratum once."""
    d, h, w = values.shape
    ranks = np.round(values.astype(np.float64) * h * w).astype(np.int64).reshape(d, -1)
    perm = (np.sort(ranks, axis=1) == np.arange(h * w)).all()
    once = (np.sort(strata(values).reshape(d, -1), axis=0) == np.arange(d)[:, None]).all()
    return "yes" if perm and once else "NO"


def sdk(binary, size, axes):
    w, h, d, t = size.split("x")
    with tempfile.TemporaryDirectory() as tmp:
        wall, status, rss, _ = timed([binary, "-o", "out", "--dimsX", w, "--dimsY", h, "--dimsZ", d,
                                      "--dimsW", t, "-i", {"2x1x1": "sc211", "2x2": "sc22"}[axes]], cwd=tmp)
    return wall, rss, status


def fig(q, name, digits=5):
    v = q.get(name)
    return "n/a" if v is None else f"{v:.{digits}f}" if digits else f"{v:.3e}"


NOTES = """
- lf_w is n/a at T = 4 (no frequency along W lies below 0.125 with 4 samples); lf_zw is
  the radial low-frequency share over each pixel's D x T plane. 2x2 masks are blue over
  that plane, not along Z alone (their lf_z is 0.6x white noise's at T = 4).
- The SDK column: its ScalarApp (sc211 for 2x1x1, sc22 for 2x2) built with g++ 12 from
  its public repository (a forced-include header for the MSVC-only calls and missing
  includes; no change to its code), run in this same session right after our row. It
  generates the 4-D mask and then crashes in its writer (signal 11), so its time is
  until the crash and there is no mask of its to score. Ratio = its wall time / our
  engine time. "not run": left out with --sdk-sizes (this run shared the 2 cores with
  other sessions, load about 10: its 64x64x16x4 2x1x1 run took 65 s here and 106 s in
  an aborted try, 2-3x its quiet 32 s, so the 128x128x32x4 ones would have taken up to
  an hour; on the quieter run of
  2026-12-15 01:48 they took 1049.5 s (2x1x1) and 245.2 s (2x2), 141x and 17x our
  engine then).
- Stratified (`stbn.stratified`, ENGINE_VERSION vc-3): stratum-by-stratum void filling,
  each pixel once per stratum and each frame W*H/D per stratum, the temporal term at
  half weight; one serial OpenCL work-item (kernels/stratified.cl).
  "vs plain" is its lf_xy and lf_z over plain STBN's of the same size and seed.
  The construction before vc-3 (a 2-D mask rotated in value per frame) had lf_xy
  about 35x plain's (0.0020 at 64x64x16).
"""


def main():
    quick = "--quick" in sys.argv
    binary = sys.argv[sys.argv.index("--sdk") + 1] if "--sdk" in sys.argv else None
    sizes = ["64x64x16x4"] if quick else ["64x64x16x4", "128x128x32x4"]
    sdk_sizes = sys.argv[sys.argv.index("--sdk-sizes") + 1].split(",") if "--sdk-sizes" in sys.argv else sizes
    rows = []
    for size in sizes:
        for axes in ("2x1x1", "2x2"):
            wall, cpu, rss, rec, _ = ours(size, "--axes", axes)
            q, t = rec["quality"], rec["timings"]
            sdk_cell = "not run" if binary else ""
            if binary and size in sdk_sizes:
                s_wall, s_rss, status = sdk(binary, size, axes)
                sdk_cell = f"{s_wall:.2f} s ({s_wall / t['total']:.1f}x our engine)" + \
                    (" (crashed writing)" if status else "")
            rows.append([f"{size} {axes}", f"{wall:.2f}", f"{cpu:.2f}", f"{t['total']:.2f}", f"{rss:.0f}",
                         fig(q, "lf_xy"), fig(q, "lf_z", 4), fig(q, "lf_w", 4), fig(q, "lf_zw", 5),
                         fig(q, "fast_error_last", 0), "", sdk_cell])
            print(" | ".join(rows[-1]), flush=True)
        white = analysis.quality_4d(analysis.white_noise([int(v) for v in size.split("x")]))
        rows.append([f"{size} white noise", "", "", "", "", fig(white, "lf_xy"), fig(white, "lf_z", 4),
                     fig(white, "lf_w", 4), fig(white, "lf_zw"), fig(white, "fast_error_last", 0), "", ""])
    for size in (["64x64x16"] if quick else ["64x64x16", "128x128x32", "64x64x64"]):
        plain = None
        for label, extra in (("plain STBN", ()), ("stratified", ("--time", "stratified"))):
            wall, cpu, rss, rec, values = ours(size, *extra)
            q, t = rec["quality"], rec["timings"]
            plain = plain or q
            versus = "" if q is plain else (f"lf_xy {q['lf_xy'] / plain['lf_xy']:.2f}x, lf_z "
                                            f"{q['lf_z'] / plain['lf_z']:.2f}x; strata exact: "
                                            f"{exact_strata(values)}")
            rows.append([f"{size} {label}", f"{wall:.2f}", f"{cpu:.2f}", f"{t['total']:.2f}", f"{rss:.0f}",
                         fig(q, "lf_xy"), fig(q, "lf_z", 4), "", "", fig(q, "fast_error_last", 0),
                         versus, ""])
            print(" | ".join(rows[-1]), flush=True)
        white = analysis.quality(analysis.white_noise([int(v) for v in size.split("x")]))
        rows.append([f"{size} white noise", "", "", "", "", fig(white, "lf_xy"), fig(white, "lf_z", 4),
                     "", "", fig(white, "fast_error_last", 0), "", ""])
    body = table(["case", "wall s (whole command)", "CPU s", "engine s", "peak RSS MiB", "lf_xy", "lf_z",
                  "lf_w", "lf_zw", "FAST err @ last frame (along z, mean over w)", "vs plain STBN",
                  "NVIDIA SDK ScalarApp (same machine, same run)"], rows) + "\n" + NOTES
    write_section("fourd", "4-D (2x1x1, 2x2) and stratified scalar masks (`stbn generate scalar`, npy)", body)


if __name__ == "__main__":
    main()
