"""Error against run time: scalar STBN and vector masks at 32x32x16, 64x64x32 and
128x128x64, with white noise of each size and the NVIDIA SDK's run times on this kind
of machine as reference points.

    python bench/quality.py [--time-budget SECONDS] [--skip-large]

Scalar STBN is one point per size (void and cluster is not an anytime algorithm); the
vector masks are curves from their checkpoints (generate(report=True): the FAST error
at the last frame after 0, 32, 64, ... steps; the figures' own time is not counted).
The 128x128x64 vector cases stop at --time-budget (default 15 s). Writes the "quality"
section of bench/RESULTS.md and bench/quality.png (needs stbn[plot]).
"""
import argparse
import pathlib
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from results import peak_rss_mib, table, write_section  # noqa: E402

from stbn.generate import generate  # noqa: E402

from stbn.spec import request  # noqa: E402

SIZES = [[32, 32, 16], [64, 64, 32], [128, 128, 64]]
VECTORS = [("vec2 signed", {"kind": "vector", "dim": 2, "range": "signed"}),
           ("unitvec3", {"kind": "unitvec", "dim": 3})]
# NVIDIA SDK on the CI kind of machine (2 cores): case -> (seconds, FAST error @ last or None)
SDK = {("scalar", 64): (2.6, None), ("scalar", 128): (77.0, 5.07e-3),
       ("vec2 signed", 32): (8.7, 1.32e-2), ("unitvec3", 32): (4.8, 1.92e-2)}


def run(spec, report=False):
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        rec = generate(*request(dict(spec, format="npy")), pathlib.Path(tmp) / "m", report=report)
        rec["wall"] = time.perf_counter() - t0
    return rec


def label(size):
    return "x".join(map(str, size))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--time-budget", type=float, default=15.0,
                        help="budget of the 128x128x64 vector cases (s)")
    parser.add_argument("--skip-large", action="store_true", help="leave out 128x128x64")
    args = parser.parse_args()
    sizes = SIZES[:2] if args.skip_large else SIZES
    rows, points, curves = [], {}, {}
    for size in sizes:
        n = size[0]
        white = run({"kind": "white", "size": size})["quality"]["fast_error_last"]
        rec = run({"kind": "scalar", "size": size})
        q, t = rec["quality"], rec["timings"]["engine_wall"]
        points[f"scalar {label(size)}"] = (t, q["fast_error_last"])
        sdk = SDK.get(("scalar", n))
        rows.append([f"{label(size)} scalar STBN", f"{t:.2f}", "", f"{q['fast_error_last']:.3e}",
                     f"{q['lf_xy']:.5f}", f"{q['lf_z']:.4f}", f"{white:.3e}",
                     f"{q['fast_error_last'] / white:.2f}",
                     "" if sdk is None else f"{sdk[0]:g} s" + ("" if sdk[1] is None else f", {sdk[1]:.2e}")])
        print(" | ".join(rows[-1]), flush=True)
        for name, fields in VECTORS:
            spec = dict(fields, size=size)
            if n == 128:
                spec["time_budget"] = args.time_budget
            white = run(dict(spec, iterations=0, start="random", time_budget=0))["quality"]["fast_error_last"]
            rec = run(spec, report=True)
            e, q, tm = rec["engine"], rec["quality"], rec["timings"]
            offset = tm.get("draw", 0.0) + tm.get("start", 0.0) + tm.get("setup", 0.0)
            curves[f"{name} {label(size)}"] = ([offset + c["seconds"] for c in e["checkpoints"]],
                                               [c["fast_error_last"] for c in e["checkpoints"]])
            sdk = SDK.get((name, n))
            rows.append([f"{label(size)} {name}", f"{offset + tm['optimise']:.2f}", f"{e['steps']} ({e['stopped']})",
                         f"{q['fast_error_last']:.3e}", f"{q['lf_xy']:.5f}", f"{q['lf_z']:.4f}",
                         f"{white:.3e}", f"{q['fast_error_last'] / white:.2f}",
                         "" if sdk is None else f"{sdk[0]:g} s, {sdk[1]:.2e}"])
            print(" | ".join(rows[-1]), flush=True)
    figure = _figure(points, curves)
    headers = ["case", "engine s", "steps", "FAST err @last", "lf_xy", "lf_z", "white FAST err",
               "vs white", "NVIDIA SDK (time, FAST err)"]
    body = (table(headers, rows) + "\n\n"
            "FAST error: Gauss 1.3435 then EMA 0.1, RMS over 256 thresholds, at the last frame. "
            "White: the baseline kind white (scalar) or the vector kind's own draw in a random "
            "arrangement (start random, 0 steps). Engine s: scalar, the whole engine; vector, draw + "
            "start + set-up + optimisation (the checkpoint figures' time left out). 128x128x64 vector cases stop at "
            f"--time-budget {args.time_budget:g} s. SDK times: its ScalarApp / VectorApp on this "
            "kind of machine (2 cores). "
            + ("Figure: [quality.png](quality.png). " if figure else "No figure (no matplotlib). ")
            + f"Peak RSS {peak_rss_mib():.0f} MiB. Machine shared with other jobs: times are noisy.")
    write_section("quality", "Error against run time (scalar and vector STBN)", body)


def _figure(points, curves):
    try:
        from stbn import plots
        plt = plots.pyplot()
    except ImportError:
        return None
    fig, ax = plt.subplots(figsize=(8, 5.5))
    colour = {label(s): f"C{i}" for i, s in enumerate(SIZES)}      # colour: size; style: kind
    style = {name: ls for (name, _), ls in zip(VECTORS, ("-", "--"))}
    for name, (x, y) in curves.items():
        kind, size = name.rsplit(" ", 1)
        ax.plot(x, y, marker=".", color=colour[size], linestyle=style[kind], label=name)
    for name, (x, y) in points.items():
        ax.plot([x], [y], marker="o", ms=9, color=colour[name.rsplit(" ", 1)[1]], linestyle="none",
                label=name + " (one run)")
    for (case, n), (t, err) in SDK.items():
        if err is not None:
            ax.plot([t], [err], marker="*", ms=12, color="k", linestyle="none")
            ax.annotate(f"SDK {case} {n}", (t, err), textcoords="offset points", xytext=(5, 5), fontsize=8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("run time (s)")
    ax.set_ylabel("FAST temporal error @ last frame")
    ax.set_title("Error against run time (stars: NVIDIA SDK, same machine kind)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return plots.save(fig, pathlib.Path(__file__).resolve().parent / "quality.png")


if __name__ == "__main__":
    main()
