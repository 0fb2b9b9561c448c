"""Scalar STBN benchmark: the `stbn generate scalar` command as users run it.

Each row is a fresh process (start-up, device set-up, generation, analysis and writing
included), timed from outside, with its own peak RSS. Quality figures come from the
mask.json the run wrote. Usage: python bench/scalar.py [--quick]
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from results import generate, table, write_section  # noqa: E402

from stbn import analysis  # noqa: E402

# The public reference generator (NVIDIA SDK ScalarApp), run on the 2-core CI machine.
REFERENCE = {"64x64x32": (2.6, 0.00078, 0.0057, None),
             "128x128x64": (77.0, 0.00077, 0.0072, 5.07e-3)}


def run(size, *extra):
    wall, usage, record, _ = generate("scalar", size, *extra)
    return wall, usage.ru_maxrss / 1024.0, record


def main():
    sizes = ["32x32x16", "64x64x32"] if "--quick" in sys.argv else \
        ["32x32x16", "64x64x32", "128x128x64", "256x256x64"]
    rows = []
    for size in sizes:
        variants = [("slice", ())] + ([("volume", ("--ranks", "volume"))] if size == "128x128x64" else [])
        for ranks, extra in variants:
            wall, rss, rec = run(size, *extra)
            q, t = rec["quality"], rec["timings"]
            ref = REFERENCE.get(size)
            rows.append([f"{size} {ranks} ranks", f"{wall:.2f}", f"{t['total']:.2f}",
                         f"{ref[0] / wall:.0f}x" if ref and ranks == "slice" else "",
                         f"{rss:.0f}", f"{q['lf_xy']:.5f}", f"{q['lf_z']:.4f}",
                         f"{q['fast_error_last']:.3e}", f"{q['histogram_deviation']:.3f}"])
            print(" | ".join(rows[-1]), flush=True)
        if size in REFERENCE:
            r = REFERENCE[size]
            rows.append([f"{size} NVIDIA SDK ScalarApp (measured on the CI machine)", f"{r[0]}", "", "", "",
                         f"{r[1]:.5f}", f"{r[2]:.4f}", f"{r[3]:.3e}" if r[3] else "", "0.14 @128"])
    w, h, d = (int(v) for v in sizes[-1].split("x"))
    white = analysis.white_noise((w, h, d))
    rows.append([f"{sizes[-1]} white noise", "", "", "", "", f"{analysis.lf_xy(white):.5f}",
                 f"{analysis.lf_z(white):.4f}", f"{analysis.fast_temporal_error(white)[-1]:.3e}",
                 f"{analysis.histogram_deviation(white):.3f}"])
    body = table(["case", "wall s (whole command)", "engine s", "vs reference",
                  "peak RSS MiB", "lf_xy", "lf_z", "FAST err @ last frame", "hist. dev. (64 bins)"],
                 rows)
    write_section("scalar", "Scalar STBN (`stbn generate scalar`, defaults, npy)", body)


if __name__ == "__main__":
    main()
