"""4-D and stratified scalar masks (issue 11): `stbn generate scalar` as users run it.

Each row is a fresh process timed from outside, with its peak RSS; quality figures come
from the mask.json it wrote. Stratified rows stand beside plain STBN of the same size.
With --sdk PATH (the NVIDIA SDK's ScalarApp, built from its public repository) its 4-D
runs are timed in the same session. Its ScalarApp generates 4-D masks but then crashes
writing them (its writer sizes the output for W = 1 and reads past it), so it gives a
run time (until the crash, after generation) but no mask to score.
Usage: python bench/fourd.py [--quick] [--sdk PATH]
"""
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from results import generate, table, write_section  # noqa: E402

from stbn import analysis  # noqa: E402


def timed(cmd, cwd=None):
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=cwd)
    _, status, usage = os.wait4(proc.pid, 0)
    return time.perf_counter() - start, status, usage.ru_maxrss / 1024.0, proc.stderr.read().decode()


def ours(size, *extra):
    wall, usage, record, _ = generate("scalar", size, *extra)
    return wall, usage.ru_maxrss / 1024.0, record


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
  engine time.
- Stratified: lf_xy about 35x plain STBN's (the target was 1.5x: not met), lf_z 10-15x,
  FAST temporal error within 1.15x of plain; all far from white noise.
"""


def main():
    quick = "--quick" in sys.argv
    binary = sys.argv[sys.argv.index("--sdk") + 1] if "--sdk" in sys.argv else None
    sizes = ["64x64x16x4"] if quick else ["64x64x16x4", "128x128x32x4"]
    rows = []
    for size in sizes:
        for axes in ("2x1x1", "2x2"):
            wall, rss, rec = ours(size, "--axes", axes)
            q, t = rec["quality"], rec["timings"]
            sdk_cell = ""
            if binary:
                s_wall, s_rss, status = sdk(binary, size, axes)
                sdk_cell = f"{s_wall:.2f} s ({s_wall / t['total']:.1f}x our engine)" + \
                    (" (crashed writing)" if status else "")
            rows.append([f"{size} {axes}", f"{wall:.2f}", f"{t['total']:.2f}", f"{rss:.0f}",
                         fig(q, "lf_xy"), fig(q, "lf_z", 4), fig(q, "lf_w", 4), fig(q, "lf_zw", 5),
                         fig(q, "fast_error_last", 0), sdk_cell])
            print(" | ".join(rows[-1]), flush=True)
        white = analysis.quality_4d(analysis.white_noise([int(v) for v in size.split("x")]))
        rows.append([f"{size} white noise", "", "", "", fig(white, "lf_xy"), fig(white, "lf_z", 4),
                     fig(white, "lf_w", 4), fig(white, "lf_zw"), fig(white, "fast_error_last", 0), ""])
    for size in (["64x64x16"] if quick else ["64x64x16", "128x128x32"]):
        for label, extra in (("plain STBN", ()), ("stratified", ("--time", "stratified"))):
            wall, rss, rec = ours(size, *extra)
            q, t = rec["quality"], rec["timings"]
            rows.append([f"{size} {label}", f"{wall:.2f}", f"{t['total']:.2f}", f"{rss:.0f}",
                         fig(q, "lf_xy"), fig(q, "lf_z", 4), "", "", fig(q, "fast_error_last", 0), ""])
            print(" | ".join(rows[-1]), flush=True)
        white = analysis.quality(analysis.white_noise([int(v) for v in size.split("x")]))
        rows.append([f"{size} white noise", "", "", "", fig(white, "lf_xy"), fig(white, "lf_z", 4),
                     "", "", fig(white, "fast_error_last", 0), ""])
    body = table(["case", "wall s (whole command)", "engine s", "peak RSS MiB", "lf_xy", "lf_z",
                  "lf_w", "lf_zw", "FAST err @ last frame (along z, mean over w)",
                  "NVIDIA SDK ScalarApp (same machine, same run)"], rows) + "\n" + NOTES
    write_section("fourd", "4-D (2x1x1, 2x2) and stratified scalar masks (`stbn generate scalar`, npy)", body)


if __name__ == "__main__":
    main()
