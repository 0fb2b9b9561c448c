"""Scalar STBN benchmark: the `stbn generate scalar` command as users run it.

Each row is a fresh `stbn` process (start-up, device set-up, generation, analysis and
writing included), timed from outside, with its own peak RSS; rows up to 128x128x64 give
the median of REPEATS such runs (results.generate compiles the package's bytecode first,
as a regular install has it). Quality figures come from the mask.json the run wrote.
CPU s is the process's user + system time (steadier than wall time on a shared
machine); "steps us/voxel" (phase 0 and the rank phases, wall) shows how the engine's
cost grows with size.
A second table runs the engine alone on one and on two PoCL threads, alternating, and
compares the wall time of its rank phases and the sha256 of the ranks.
Usage: python bench/scalar.py [--quick | --no-512]
"""
import json
import os
import statistics
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from results import generate, table, write_section  # noqa: E402

import numpy as np  # noqa: E402

from stbn import analysis  # noqa: E402
from stbn.kernels.void_and_cluster import PARALLEL_MIN  # noqa: E402

# The public reference generator (NVIDIA SDK ScalarApp), run on the 2-core CI machine.
REFERENCE = {"64x64x32": (2.6, 0.00078, 0.0057, None),
             "128x128x64": (77.0, 0.00077, 0.0072, 5.07e-3)}


def run(size, *extra, repeats=1):
    """Median wall and CPU s of `repeats` runs, their largest peak RSS and a mask.json
    (the same mask every time)."""
    runs = [generate("scalar", size, *extra) for _ in range(repeats)]
    return (statistics.median(r[0] for r in runs),
            statistics.median(r[1].ru_utime + r[1].ru_stime for r in runs),
            max(r[1].ru_maxrss for r in runs) / 1024.0, runs[0][2])


# One engine run in a fresh process: its timings and the sha256 of its ranks.
ENGINE = """import hashlib, json, sys
from stbn.kernels.void_and_cluster import void_and_cluster_ranks
ranks, facts = void_and_cluster_ranks(tuple(int(v) for v in sys.argv[1].split("x")),
                                      parallel=sys.argv[2] == "parts")
print(json.dumps({"timings": facts["timings"], "parallel": facts["parallel"],
                  "switches": facts["core_switches"],
                  "sha256": hashlib.sha256(ranks.tobytes()).hexdigest()}))
"""
MODES = [("one queue per phase", 1), ("one queue per phase", 2), ("parts", 2)]


def threads(size, repeats):
    """Rows comparing the rank phases on 1 and 2 PoCL threads: phase 1 on a second
    queue beside phases 2-3 (the default), or both split in two parts (rank_batches)."""
    runs = {mode: [] for mode in MODES}
    for _ in range(repeats):
        for mode in MODES:
            env = {**os.environ, "POCL_MAX_PTHREAD_COUNT": str(mode[1])}
            out = subprocess.run([sys.executable, "-c", ENGINE, size, mode[0]], env=env,
                                 check=True, capture_output=True, text=True).stdout
            runs[mode].append(json.loads(out))
    hashes = {r["sha256"] for got in runs.values() for r in got}
    one = runs[MODES[0]]
    rows = []
    for mode, got in runs.items():
        rows.append([size, mode[0] + (" (rank_batches)" if got[0]["parallel"] else ""), str(mode[1]),
                     f"{statistics.median(r['timings']['voids'] for r in got):.2f}",
                     f"{statistics.median(r['timings']['total'] for r in got):.2f}",
                     f"{statistics.median(o['timings']['voids'] / r['timings']['voids'] for o, r in zip(one, got)):.2f}x",
                     got[0]["sha256"][:16], str(len(hashes) == 1),
                     "; ".join(str(r["switches"]) for r in got) if got[0]["parallel"] else ""])
    return rows


# Short runs are noisy on a shared machine: their rows give the median of REPEATS.
SHORT = {"32x32x16", "64x64x32", "128x128x64"}
REPEATS = 5
THREAD_REPEATS = 3


def main():
    sizes = ["32x32x16", "64x64x32"] if "--quick" in sys.argv else \
        ["32x32x16", "64x64x32", "128x128x64", "256x256x64"] + \
        ([] if "--no-512" in sys.argv else ["512x512x128"])
    rows = []
    for size in sizes:
        variants = [("slice", ())] + ([("volume", ("--ranks", "volume"))] if size == "128x128x64" else [])
        for ranks, extra in variants:
            wall, cpu, rss, rec = run(size, *extra, repeats=REPEATS if size in SHORT else 1)
            q, t = rec["quality"], rec["timings"]
            ref = REFERENCE.get(size)
            voxels = np.prod([int(v) for v in size.split("x")])
            rows.append([f"{size} {ranks} ranks", f"{wall:.2f}", f"{cpu:.2f}", f"{t['total']:.2f}",
                         f"{1e6 * (t['reorganise'] + t['voids']) / voxels:.2f}",
                         f"{ref[0] / wall:.0f}x" if ref and ranks == "slice" else "",
                         f"{rss:.0f}", f"{q['lf_xy']:.5f}", f"{q['lf_z']:.4f}",
                         f"{q['fast_error_last']:.3e}", f"{q['histogram_deviation']:.3f}"])
            print(" | ".join(rows[-1]), flush=True)
        if size in REFERENCE:
            r = REFERENCE[size]
            rows.append([f"{size} NVIDIA SDK ScalarApp (measured on the CI machine)", f"{r[0]}", "", "", "", "", "",
                         f"{r[1]:.5f}", f"{r[2]:.4f}", f"{r[3]:.3e}" if r[3] else "", "0.14 @128"])
    white_size = sizes[min(3, len(sizes) - 1)]          # 256x256x64 at most
    w, h, d = (int(v) for v in white_size.split("x"))
    white = analysis.white_noise((w, h, d))
    rows.append([f"{white_size} white noise", "", "", "", "", "", "", f"{analysis.lf_xy(white):.5f}",
                 f"{analysis.lf_z(white):.4f}", f"{analysis.fast_temporal_error(white)[-1]:.3e}",
                 f"{analysis.histogram_deviation(white):.3f}"])
    body = table(["case", f"wall s (whole command; median of {REPEATS} up to 128x128x64)", "CPU s",
                  "engine s", "steps us/voxel", "vs reference", "peak RSS MiB", "lf_xy", "lf_z", "FAST err @ last frame", "hist. dev. (64 bins)"],
                 rows)
    speed = [("64x64x32", THREAD_REPEATS)] if "--quick" in sys.argv else \
        [("128x128x64", THREAD_REPEATS), ("256x256x64", THREAD_REPEATS)] + \
        ([] if "--no-512" in sys.argv else [("512x512x128", 1)])     # ~3 min a repeat
    body += f"\n\nEngine alone, rank phases on 1 and 2 PoCL threads (medians of {THREAD_REPEATS} alternating " \
            "runs, 512x512x128 one; \"vs first\": the first row's rank phases time over this row's, run by run; " \
            "the last column lists, per run, the steps where a phase went to two cores or back to " \
            "one as [step, cores] (two cores where a CPU was idle and they beat one core by " \
            "GAIN); by default this runs from " \
            f"{PARALLEL_MIN} voxels on):\n\n" + \
            table(["size", "rank phases", "PoCL threads", "rank phases wall s", "engine wall s",
                   "vs first", "sha256", "same bytes", "core switches"],
                  [row for size, repeats in speed for row in threads(size, repeats)])
    body += (f"\n\nLoad average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores "
             "(other jobs share the machine: compare rows of one run, and CPU beside wall).")
    write_section("scalar", "Scalar STBN (`stbn generate scalar`, defaults, npy)", body)


if __name__ == "__main__":
    main()
