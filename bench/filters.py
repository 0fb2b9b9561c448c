"""Filter-adapted masks bench: `stbn generate KIND --filter-xy F --filter-z G` against
today's masks of the same kind and white noise, scored under the filters (issue 7).

    python bench/filters.py [--quick]

Every generated row is a fresh CLI process timed from outside: wall time of the whole
command and its CPU time (user + system, all threads: the machine is shared, so CPU
time is the steadier figure). The adaptation rows score masks adapted to box:3 and to
gauss:1.3435 under both filters. The error-against-time tables come from separate
--report runs (their checkpoint times leave out the figures' own time). Writes the
"filters" section of bench/RESULTS.md.
"""
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from results import table, write_section  # noqa: E402

from stbn import analysis  # noqa: E402

GAUSS, EMA = "gauss:1.3435", "ema:0.1"
SCALAR_BUDGET = 44          # seconds of start + swaps: the whole command within 60 s
VECTOR_BUDGET = 20


def run(kind, size, *flags):
    """(wall s, cpu s, record, values) of one `stbn generate` process."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "mask")
        cmd = [sys.executable, "-m", "stbn.client.cli", "generate", kind, "--size", size,
               "--format", "npy", "-o", out, "--quiet", *flags]
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, stderr=subprocess.PIPE)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - start
        if status != 0:
            raise SystemExit(f"{kind} {size} {flags} failed: {proc.stderr.read().decode()}")
        with open(os.path.join(out, "mask.json")) as f:
            record = json.load(f)
        values = np.load(os.path.join(out, "mask.npy"))
    return wall, usage.ru_utime + usage.ru_stime, record, values


def filters_flags(fxy, fz):
    return ["--filter-xy", fxy, "--filter-z", fz]


def error(values, fxy=GAUSS, fz=EMA):
    return float(analysis.temporal_error(values, fxy, fz)[-1])


def headline(kind, size, extra, budget, target_ratio=None, target_error=None):
    """Rows for white, today's mask and the adapted one; returns (rows, today's error)."""
    rows = []
    _, _, rec, today = run(kind, size, *extra)
    w, h, d = (int(v) for v in size.split("x"))
    white = analysis.white_noise((w, h, d), seed=1) if kind == "scalar" else None
    if white is not None:
        rows.append([f"{kind} {size} white", "", "", "", "", f"{error(white):.3e}",
                     f"{analysis.lf_xy(white):.4f}", f"{analysis.histogram_deviation(white):.3f}", ""])
    base = error(today)
    rows.append([f"{kind} {size} today (no filters)", f"{rec['timings']['engine_wall']:.1f}", "",
                 "", "", f"{base:.3e}", f"{rec['quality']['lf_xy']:.4f}",
                 _hist(rec), ""])
    wall, cpu, rec, adapted = run(kind, size, *extra, *filters_flags(GAUSS, EMA),
                                  "--time-budget", str(budget))
    e = error(adapted)
    met = []
    if target_error is not None:
        met.append(f"err <= {target_error:g}: {'yes' if e <= target_error else 'no'}")
        met.append(f"lf_xy <= 0.0008: {'yes' if rec['quality']['lf_xy'] <= 0.0008 else 'no'}")
        met.append(f"<= 60 s: {'yes' if wall <= 60 else 'no'}")
        met.append(f"flat: {'yes' if rec['quality']['histogram_deviation'] == 0 else 'no'}")
    if target_ratio is not None:
        met.append(f"ratio {e / base:.3f} <= {target_ratio}: {'yes' if e <= target_ratio * base else 'no'}")
    rows.append([f"{kind} {size} adapted {GAUSS} + {EMA}", f"{wall:.1f}", f"{cpu:.1f}",
                 rec["engine"]["steps"], rec["engine"]["swaps"], f"{e:.3e}",
                 f"{rec['quality']['lf_xy']:.4f}", _hist(rec), "; ".join(met)])
    for r in rows:
        print(" | ".join(str(c) for c in r), flush=True)
    return rows


def _hist(rec):
    v = rec["quality"].get("histogram_deviation")
    return "" if v is None else f"{v:.3f}"


def adaptation(size, fz, budget):
    """Masks adapted to box:3 and to gauss, each scored under both filters."""
    scores = {}
    for made in ("box:3", GAUSS):
        _, _, _, v = run("scalar", size, *filters_flags(made, fz), "--time-budget", str(budget))
        scores[made] = {scored: error(v, scored, fz) for scored in ("box:3", GAUSS)}
    _, _, _, today = run("scalar", size)
    rows = []
    for made, s in [("today (no filters)", {f: error(today, f, fz) for f in ("box:3", GAUSS)})] + list(scores.items()):
        rows.append([f"scalar {size}, {fz}", made, f"{s['box:3']:.4e}", f"{s[GAUSS]:.4e}"])
    ok = (scores["box:3"]["box:3"] < scores[GAUSS]["box:3"]
          and scores[GAUSS][GAUSS] < scores["box:3"][GAUSS])
    rows.append([f"scalar {size}, {fz}", "each wins under its own filter", "yes" if ok else "no", ""])
    for r in rows:
        print(" | ".join(str(c) for c in r), flush=True)
    return rows


def curve(kind, size, extra, budget):
    """Error against run time: the checkpoints of a --report run."""
    _, _, rec, _ = run(kind, size, *extra, *filters_flags(GAUSS, EMA), "--time-budget",
                       str(budget), "--report")
    start = rec["timings"]["start"]
    return [[f"{kind} {size}", f"{start + c['seconds']:.1f}", c["steps"], c["swaps"],
             f"{c['error_last']:.3e}", f"{c['lf_xy']:.4f}"] for c in rec["engine"]["checkpoints"]]


def main():
    quick = "--quick" in sys.argv
    big = "64x64x32" if quick else "128x128x64"
    rows = headline("scalar", big, [], SCALAR_BUDGET, target_error=3.6e-3)
    for kind, extra in (("unitvec", ["--dim", "3"]), ("cosine", [])):
        rows += headline(kind, "64x64x32", extra, VECTOR_BUDGET, target_ratio=0.85)
    adapt = adaptation("64x64x1", "none", 5) + adaptation("64x64x32", EMA, 15)
    curves = curve("scalar", big, [], SCALAR_BUDGET)
    for kind, extra in (("unitvec", ["--dim", "3"]), ("cosine", [])):
        curves += curve(kind, "64x64x32", extra, VECTOR_BUDGET)
    body = "\n\n".join([
        table(["case", "wall s (whole command)", "CPU s", "steps", "swaps",
               f"error @last ({GAUSS} + {EMA})", "lf_xy", "hist. dev.", "targets"], rows),
        "Adaptation: error at the last frame of masks adapted to each spatial filter, "
        "scored under each (lower is better):",
        table(["case", "adapted to", "scored under box:3", f"scored under {GAUSS}"], adapt),
        "Error against run time (seconds from the start of the engine, start included; "
        f"checkpoints of --report runs), {GAUSS} + {EMA}:",
        table(["case", "s", "steps", "swaps", "error @last", "lf_xy"], curves),
        f"Time budgets: scalar {SCALAR_BUDGET} s, vectors {VECTOR_BUDGET} s (start + swaps). "
        "today = `stbn generate KIND` without filters (scalar: void and cluster; vectors: "
        "4000 swap steps). FAST published 3.80e-3 for its product filter at 128x128x64 "
        "(STBN 5.08e-3). Machine shared with other jobs: wall times are noisy, CPU times "
        "are the sum over both cores."])
    write_section("filters", "Filter-adapted masks (`--filter-xy/--filter-z`)", body)


if __name__ == "__main__":
    main()
