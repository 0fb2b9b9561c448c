"""Filter-adapted masks bench: `stbn generate KIND --filter-xy F --filter-z G` against
today's masks of the same kind and white noise, scored under the filters (issues 7, 21).

    python bench/filters.py [--quick] [--targets]

--targets: only the targets table (its own section of RESULTS.md).

The targets table (issue 21): size, filter pair, ours (default schedule), plain STBN,
white noise, time; every pair of the README's vocabulary at 64x64x32; vector kinds
with a temporal filter alone. `uptime`'s load is printed and written with the figures.

Every generated row is a fresh CLI process timed from outside: wall time of the whole
command and its CPU time (user + system, all threads: the machine is shared, so CPU
time is the steadier figure). Adapted vector rows run a fixed number of swap steps, so
their bytes (and errors) are the same on every machine. The adaptation rows score masks
adapted to box:3 and to gauss:1.3435 under both filters. The error-against-time tables
come from separate --report runs (their checkpoint times leave out the figures' own
time). Writes the "filters" section of bench/RESULTS.md.
"""
import os
import subprocess
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from results import generate, peak_rss_mib, table, write_section  # noqa: E402

from stbn import analysis, filters  # noqa: E402

GAUSS, EMA = "gauss:1.3435", "ema:0.1"
SCALAR_BUDGET = 30          # seconds of start + swaps for the anytime rows (whole command < 60 s)
GRID_XY = ("box:3", GAUSS, "binomial:3", "none")
GRID_Z = (EMA, "box:8", "gauss:2", "none")
TARGET_HEADERS = ["size", "filter pair", "ours", "plain STBN", "white", "ours / plain",
                  "lf_xy ours / white", "wall s (CPU s)", "steps", "start", "target met"]
VECTOR_STEPS = 512          # swap steps of the adapted vector rows (fixed: same bytes everywhere)
HEADERS = ["case", "wall s (whole command)", "CPU s", "steps", "swaps",
           f"error @last ({GAUSS} + {EMA})", "steady state", "lf_xy", "lf_z",
           "hist. dev. (scalar) / fresh half-spaces per frame (vectors, vc-2)", "targets"]


def run(kind, size, *flags):
    """(wall s, cpu s, record, values) of one `stbn generate` process."""
    wall, usage, record, values = generate(kind, size, *flags)
    return wall, usage.ru_utime + usage.ru_stime, record, values


def filters_flags(fxy, fz, combine="product"):
    return ["--filter-xy", fxy, "--filter-z", fz, "--combine", combine]


def error(values, fxy=GAUSS, fz=EMA):
    return float(analysis.temporal_error(values, fxy, fz)[-1])


def steady(values, fxy=GAUSS, fz=EMA):
    """The last frame's error with the mask played twice: the periodic steady state
    (the first period's last frame can be better: every pixel has just seen each of
    its values once)."""
    return float(analysis.temporal_error(np.concatenate([values, values]), fxy, fz)[-1])


def fresh(values, fxy=GAUSS, fz=EMA):
    """Unit vectors: the last frame's error with 256 random half-spaces through the
    origin drawn anew in every frame, `stbn analyze`'s figure before ENGINE_VERSION vc-3
    (pairs of texels in different frames average out there), for comparison with older
    results; `stbn analyze` now uses the same half-spaces in every frame."""
    from stbn.kernels.temporal_error import temporal_error_curve
    c = values.shape[-1]
    drawn = lambda z: (analysis._random_directions(analysis.ANALYSIS_SEED, z, 256, c),  # noqa: E731
                       np.zeros(256))
    curve = temporal_error_curve(values, drawn, filters.parse_xy(fxy), filters.parse_z(fz))
    return float(curve[-1])


def row(label, values, wall="", cpu="", rec=None, targets=""):
    e = rec["engine"] if rec else {}
    return [label, wall if wall == "" else f"{wall:.1f}", cpu if cpu == "" else f"{cpu:.1f}",
            e.get("steps", ""), e.get("swaps", ""), f"{error(values):.3e}", f"{steady(values):.3e}",
            f"{analysis.lf_xy(values):.4f}", f"{analysis.lf_z(values):.4f}",
            f"{analysis.histogram_deviation(values):.3f}" if values.ndim == 3 else f"{fresh(values):.3e}",
            targets]


def target_row(kind, size, fxy, fz, plain, target, *extra):
    """One row of the targets table: kind at size adapted to (fxy, fz) against plain
    (the kind's mask without filters, already made) and white noise. target(ours,
    plain, seconds) -> text."""
    w, h, d = (int(v) for v in size.split("x"))
    white = analysis.white_noise((w, h, d), seed=1)
    if fxy == fz == "none":
        ours, wall, cpu, rec = plain, None, None, None      # no filter: plain STBN itself
    else:
        wall, cpu, rec, ours = run(kind, size, *extra, *filters_flags(fxy, fz))
    e, p, wn = (error(m, fxy, fz) for m in (ours, plain, white))
    lf, lw = analysis.lf_xy(ours), analysis.lf_xy(white)
    eng = rec["engine"] if rec else {}
    return [f"{kind} {size}", f"{fxy} + {fz}", f"{e:.3e}", f"{p:.3e}", f"{wn:.3e}", f"{e / p:.3f}",
            f"{lf:.4f} / {lw:.4f}", "" if wall is None else f"{wall:.1f} ({cpu:.1f})",
            eng.get("steps", ""), eng.get("start", "plain (no filter)"),
            target(e, p, wall) + ("" if lf <= lw else "; lf_xy above white: NO")]


def target_rows(quick):
    yes = lambda ok: "yes" if ok else "NO"  # noqa: E731
    rows = []
    for size, target in (("32x32x16", lambda e, p, t: f"<= 5.0e-3 (FAST's program 5.38e-3): {yes(e <= 5.0e-3)}; "
                                                        f"<= 60 s: {yes(t <= 60)}"),
                         ("64x64x16", lambda e, p, t: f"<= 0.90x plain: {yes(e <= 0.9 * p)}"),
                         (None if quick else "128x128x64",
                          lambda e, p, t: f"<= 2.9e-3: {yes(e <= 2.9e-3)}; <= 60 s: {yes(t <= 60)}")):
        if size:
            _, _, _, plain = run("scalar", size)
            rows.append(show([target_row("scalar", size, GAUSS, EMA, plain, target)])[0])
    size = "32x32x32" if quick else "64x64x32"
    _, _, _, plain = run("scalar", size)
    for fxy in GRID_XY:
        for fz in GRID_Z:
            rows.append(show([target_row("scalar", size, fxy, fz, plain, lambda e, p, t: (
                "none x none: plain STBN" if fxy == fz == "none" else f"<= 0.95x plain: {yes(e <= 0.95 * p)}"))])[0])
    for kind, extra in (("unitvec", ["--dim", "3"]), ("cosine", [])):
        _, _, _, plain = run(kind, size, *extra)
        rows.append(show([target_row(kind, size, "none", EMA, plain,
                                     lambda e, p, t: f"<= plain: {yes(e <= p)}", *extra)])[0])
    return rows


def scalar_rows(size):
    w, h, d = (int(v) for v in size.split("x"))
    rows = [row(f"scalar {size} white", analysis.white_noise((w, h, d), seed=1))]
    wall, cpu, rec, today = run("scalar", size)
    rows.append(row(f"scalar {size} today (no filters)", today, wall, cpu, rec))
    for label, extra in (("adapted (default schedule)", []),
                         (f"adapted + swaps ({SCALAR_BUDGET} s budget)",
                          ["--iterations", "100000", "--time-budget", str(SCALAR_BUDGET)])):
        wall, cpu, rec, v = run("scalar", size, *filters_flags(GAUSS, EMA), *extra)
        e = error(v)
        met = (f"err <= 3.6e-3: {'yes' if e <= 3.6e-3 else 'no'}; "
               f"lf_xy <= 0.0008: {'yes' if analysis.lf_xy(v) <= 0.0008 else 'no'}; "
               f"<= 60 s: {'yes' if wall <= 60 else 'no'}; "
               f"flat: {'yes' if analysis.histogram_deviation(v) == 0 else 'no'}")
        rows.append(row(f"scalar {size} {label}", v, wall, cpu, rec, met))
    return rows


def vector_rows(kind, extra):
    size = "64x64x32"
    wall, cpu, rec, today = run(kind, size, *extra)
    base = error(today)
    rows = [row(f"{kind} {size} today (no filters)", today, wall, cpu, rec)]
    wall, cpu, rec, v = run(kind, size, *extra, *filters_flags(GAUSS, EMA),
                            "--iterations", str(VECTOR_STEPS))
    ratio = error(v) / base
    rows.append(row(f"{kind} {size} adapted, product, {VECTOR_STEPS} steps", v, wall, cpu, rec,
                    f"ratio {ratio:.3f} <= 0.85: {'yes' if ratio <= 0.85 else 'no'}"))
    return rows, base


def adaptation(size, fz):
    """Masks adapted to box:3 and to gauss, each scored under both filters."""
    scores = {}
    _, _, _, today = run("scalar", size)
    scores["today (no filters)"] = {f: error(today, f, fz) for f in ("box:3", GAUSS)}
    for made in ("box:3", GAUSS):
        _, _, _, v = run("scalar", size, *filters_flags(made, fz))
        scores[made] = {scored: error(v, scored, fz) for scored in ("box:3", GAUSS)}
    rows = [[f"scalar {size}, z {fz}", made, f"{s['box:3']:.4e}", f"{s[GAUSS]:.4e}"]
            for made, s in scores.items()]
    ok = (scores["box:3"]["box:3"] < scores[GAUSS]["box:3"]
          and scores[GAUSS][GAUSS] < scores["box:3"][GAUSS])
    rows.append([f"scalar {size}, z {fz}", "each wins under its own filter", "yes" if ok else "no", ""])
    return rows


def curve(kind, size, extra, schedule, base):
    """Error against run time: the checkpoints of a --report run; base: today's error
    (the ratio column), or None."""
    _, _, rec, _ = run(kind, size, *extra, *filters_flags(GAUSS, EMA), *schedule, "--report")
    start = rec["timings"].get("start", 0.0)
    return [[f"{kind} {size}", f"{start + c['seconds']:.1f}", c["steps"], c["swaps"],
             f"{c['error_last']:.3e}", "" if base is None else f"{c['error_last'] / base:.3f}",
             f"{c['lf_xy']:.4f}"] for c in rec["engine"]["checkpoints"]]


def show(rows):
    for r in rows:
        print(" | ".join(str(c) for c in r), flush=True)
    return rows


def main():
    quick = "--quick" in sys.argv
    big = "64x64x32" if quick else "128x128x64"
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print("load:", load, flush=True)
    targets = target_rows(quick)
    load_end = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    threads = os.environ.get("POCL_MAX_PTHREAD_COUNT")
    threads = f"POCL_MAX_PTHREAD_COUNT={threads}" if threads else "PoCL's default threads"
    write_section("filter-targets", "Filter-adapted masks: targets (issue 21)", "\n\n".join([
        "Error at the last frame under each row's own filter pair (`stbn analyze`); ours = "
        "`stbn generate KIND --filter-xy F --filter-z G` with the default schedule, plain "
        "STBN = the same command without filters, white = white noise; wall and CPU "
        f"seconds of the whole command ({threads}; 2 shared cores: wall times are noisy). "
        f"`uptime` at the start: `{load}`; at the end: `{load_end}`.",
        table(TARGET_HEADERS, targets)]))
    if "--targets" in sys.argv:
        return
    rows = show(scalar_rows(big))
    vectors = (("unitvec", ["--dim", "3"]), ("cosine", []))
    bases = {}
    for kind, extra in vectors:
        vector_rows_, bases[kind] = vector_rows(kind, extra)
        rows += show(vector_rows_)
    adapt = show(adaptation("64x64x1", "none") + adaptation("64x64x32", EMA))
    curves = show(curve("scalar", big, [], ["--iterations", "100000", "--time-budget",
                                            str(SCALAR_BUDGET)], None))
    for kind, extra in vectors:
        curves += show(curve(kind, "64x64x32", extra, ["--iterations", str(VECTOR_STEPS)],
                             bases[kind]))
    body = "\n\n".join([
        table(HEADERS, rows),
        "Adaptation: error at the last frame of scalar masks adapted to each spatial filter "
        "(default schedule), scored under each (lower is better):",
        table(["case", "adapted to", "scored under box:3", f"scored under {GAUSS}"], adapt),
        "Error against run time (seconds since the engine started, the start included; "
        "checkpoints of --report runs: scalar with --time-budget, vectors with "
        f"--iterations {VECTOR_STEPS}; / today: against the today row of the same kind), "
        f"{GAUSS} + {EMA}:",
        table(["case", "s", "steps", "swaps", "error @last", "/ today", "lf_xy"], curves),
        "today = `stbn generate KIND` without filters (scalar: void and cluster with the "
        "STBN Gaussians; vectors: curve start + 4000 swap steps). adapted = the same "
        "command with `--filter-xy gauss:1.3435 --filter-z ema:0.1` (scalar: void and "
        "cluster with the loss's energy or plain STBN, whichever has the lower loss, then "
        "swaps on the loss (default: as many steps as ~20 s allow, at most 1024); vectors: curve start, then "
        f"{VECTOR_STEPS} steps of the product loss's swaps). error @last: `stbn analyze` "
        "under that filter pair (FAST's script; FAST published 3.80e-3 for its product "
        "filter at 128x128x64, STBN 5.08e-3); vectors are binarised with the same 256 "
        "random half-spaces in every frame (ENGINE_VERSION vc-3), the last column with "
        "half-spaces drawn anew per frame as before vc-3 (there only each frame's spatial "
        "term counts). steady state: the last frame with the mask played twice. Machine "
        "shared with other jobs: wall times are noisy; CPU s is user + system over both "
        "cores. "
        f"Bench peak RSS {peak_rss_mib():.0f} MiB."])
    write_section("filters", "Filter-adapted masks (`--filter-xy/--filter-z`)", body)


if __name__ == "__main__":
    main()
