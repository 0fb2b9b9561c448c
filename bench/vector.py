"""Vector STBN bench: time, energy and quality of the swap optimiser, with two
unoptimised rows per case: white (the stratified draw in a random arrangement) and
the curve-inversion start alone.

    python bench/vector.py [--skip-large]

The 32x32x16 cases run with a 1 s optimisation budget (the issue's targets); the
larger ones run their default schedule. The 128x128x64 cases also record the quality
figures at the optimiser's checkpoints: an error-against-time table (issue 12: lf_z
<= 0.015 and FAST error <= 1.1e-2 within 60 s of engine time), and run once more as
the whole command a user runs (`stbn generate KIND ... --format npy`, default threads;
issue 20: <= 60 s). Writes the "vector" section of bench/RESULTS.md.
"""
import argparse
import pathlib
import sys
import tempfile

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from results import generate as whole_command, peak_rss_mib, table, write_section  # noqa: E402

from stbn.generate import generate  # noqa: E402

from stbn.spec import request  # noqa: E402

CASES = [  # (label, spec fields, targets: fast, lf_xy, lf_z or None)
    ("32x32x16 vector dim 2 signed", {"kind": "vector", "dim": 2, "range": "signed",
                                      "size": [32, 32, 16], "time_budget": 1.0}, (1.32e-2, 0.0043, 0.021)),
    ("32x32x16 unitvec2", {"kind": "unitvec", "dim": 2, "size": [32, 32, 16], "time_budget": 1.0}, None),
    ("32x32x16 unitvec3", {"kind": "unitvec", "dim": 3, "size": [32, 32, 16], "time_budget": 1.0},
     (1.92e-2, 0.0039, 0.019)),
    ("64x64x32 cosine", {"kind": "cosine", "size": [64, 64, 32]}, None),
]
LARGE = [
    ("128x128x64 unitvec3", {"kind": "unitvec", "dim": 3, "size": [128, 128, 64]}, None),
    ("128x128x64 cosine", {"kind": "cosine", "size": [128, 128, 64]}, None),
]
CONVERGED = {"fast_error_last": 1.1e-2, "lf_z": 0.015}   # issue 12, within ENGINE_SECONDS
ENGINE_SECONDS = 60.0
WHOLE_SECONDS = 60.0      # issue 20: the whole command of the 128x128x64 cases


def run(spec, report=False):
    with tempfile.TemporaryDirectory() as tmp:
        rec = generate(*request(dict(spec, format="npy")), pathlib.Path(tmp) / "m", report=report)
    return rec


def convergence_rows(label, rec):
    """One row per checkpoint: engine seconds so far (draw + start + set-up + swaps;
    the checkpoints' own figures not counted), the swaps' CPU seconds, the figures."""
    t = rec["timings"]
    before = t.get("draw", 0.0) + t.get("start", 0.0) + t.get("setup", 0.0)
    rows, reached = [], None
    for c in rec["engine"]["checkpoints"]:
        seconds = before + c["seconds"]
        met = all(c[k] <= v for k, v in CONVERGED.items())
        if met and reached is None:
            reached = seconds
        rows.append([label, c["steps"], f"{seconds:.1f}", f"{c['cpu_seconds']:.1f}", f"{c['energy']:.5f}",
                     f"{c['fast_error_last']:.3e}", f"{c['lf_xy']:.4f}", f"{c['lf_z']:.4f}",
                     "yes" if met and seconds <= ENGINE_SECONDS else ("yes, late" if met else "no")])
    return rows, reached


def whole_rows(label, spec):
    """The spec as one `stbn generate` process: wall and CPU s, peak RSS, figures."""
    flags = [f for k, v in spec.items() if k not in ("kind", "size") for f in (f"--{k}", str(v))]
    wall, usage, rec, _ = whole_command(spec["kind"], "x".join(map(str, spec["size"])), *flags)
    q = rec["quality"]
    met = (wall <= WHOLE_SECONDS and q["fast_error_last"] <= CONVERGED["fast_error_last"]
           and q["lf_z"] <= CONVERGED["lf_z"])
    return [label, f"{wall:.1f}", f"{usage.ru_utime + usage.ru_stime:.1f}",
            f"{usage.ru_maxrss / 1024:.0f}", f"{rec['timings']['engine_wall']:.1f}",
            rec["engine"]["steps"], f"{q['fast_error_last']:.3e}", f"{q['lf_z']:.4f}",
            "yes" if met else "no"]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--skip-large", action="store_true", help="leave out the 128x128x64 cases")
    args = parser.parse_args()
    rows, curve, reached, whole = [], [], [], []
    large = [] if args.skip_large else LARGE
    for label, spec, target in CASES + large:
        for suffix, extra in ((" white", {"iterations": 0, "start": "random"}),
                              (" curve start", {"iterations": 0}), ("", {})):
            report = not extra and label in {c[0] for c in large}
            rec = run(dict(spec, **extra), report)
            if report:
                more, when = convergence_rows(label, rec)
                curve += more
                reached.append(f"{label}: {'not within the run' if when is None else f'{when:.1f} s'}")
            e, q, t = rec["engine"], rec["quality"], rec["timings"]
            met = ""
            if target and not extra:
                ok = [q["fast_error_last"] <= target[0], q["lf_xy"] <= target[1], q["lf_z"] <= target[2]]
                met = " / ".join("yes" if o else "no" for o in ok)
            rows.append([label + suffix, f"{t.get('start', 0.0):.2f}",
                         f"{t.get('start', 0.0) + t['optimise']:.2f}", e["steps"], e["swaps"], e["stopped"],
                         f"{e['energy']:.5f}", f"{q['fast_error_last']:.3e}", f"{q['lf_xy']:.4f}",
                         f"{q['lf_z']:.4f}", met, f"{rec['timings']['engine_wall']:.1f}"])
            print(" | ".join(str(c) for c in rows[-1]), flush=True)
    for label, spec, _ in large:
        whole.append(whole_rows(label, spec))
        print(" | ".join(str(c) for c in whole[-1]), flush=True)
    headers = ["case", "start s", "start + optimise s", "steps", "swaps", "stopped", "energy", "FAST err @last",
               "lf_xy", "lf_z", "targets met (FAST / lf_xy / lf_z)", "engine wall s"]
    body = (table(headers, rows) + "\n\n"
            "White rows: the stratified per-frame draw in a random arrangement (start random, "
            "0 steps); curve start rows: the curve-inversion start alone (0 steps). "
            "Defaults otherwise (temporal_weight 3). "
            "Targets (NVIDIA SDK VectorApp, measured on the CI machine): vec2 signed 1.32e-2 / 0.0043 / 0.021 "
            "after 8.7 s; unitvec3 1.92e-2 / 0.0039 / 0.019 after 4.8 s. The 32x32x16 cases use "
            "--time-budget 1, which covers the start (scalar masks + sorting) and the swaps; "
            "the step count reached is in the steps column. "
            f"Peak RSS {peak_rss_mib():.0f} MiB. Machine shared with other jobs: times are noisy.")
    if whole:
        body += ("\n\nWhole command (`stbn generate KIND --size 128x128x64 --format npy`, its own "
                 "process, default threads: both cores); CPU s over all threads; peak RSS of that "
                 f"process. Target (issue 20): <= {WHOLE_SECONDS:.0f} s with FAST err <= 1.1e-2 and "
                 "lf_z <= 0.015.\n\n"
                 + table(["case", "wall s", "CPU s", "peak RSS MiB", "engine wall s", "steps",
                          "FAST err @last", "lf_z", "target met"], whole))
    if curve:
        body += ("\n\nError against time, 128x128x64 (default spec; figures at the optimiser's "
                 "checkpoints). engine s: draw + curve start + set-up + swaps so far, wall; swaps CPU s: "
                 "the swaps' CPU time over all threads (on a busy machine wall time grows, CPU time much "
                 "less). The main table's engine wall s of these two rows includes the checkpoints' "
                 "figures. Targets (issue 12): FAST err <= 1.1e-2 and lf_z <= 0.015 within "
                 f"{ENGINE_SECONDS:.0f} s.\n\n"
                 + table(["case", "steps", "engine s", "swaps CPU s", "energy", "FAST err @last", "lf_xy",
                          "lf_z", "targets met"], curve)
                 + "\n\nFirst checkpoint meeting both targets: " + "; ".join(reached) + ".")
    write_section("vector", "Vector STBN (swap optimiser)", body)


if __name__ == "__main__":
    main()
