"""The `stbn` command: generate masks locally, analyse masks, list devices; the
service commands (request, status, fetch, cancel) live in remote.py, serve in
service/command.py; what they all share in common.py.

Exit codes: 0 ok, 1 the work failed, 2 bad usage or input (one line on stderr).
"""
import argparse
import json
import math
import os
import pathlib
import sys

# Before NumPy loads: no figure of ours uses threaded BLAS, and OpenBLAS's threads spin
# for ~0.1 s of CPU at start-up, on the core the engine's second queue runs on.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from stbn import spec as specs  # noqa: E402
from stbn.analysis import FILTER_XY, FILTER_Z  # noqa: E402
from stbn.client.common import (Parser, ProgressBar, UsageError, add_spec_flags, check_output,  # noqa: E402
                                flag_error, spec_from_args)
from stbn.kinds import KINDS, PURPOSES  # noqa: E402


def _figure(value):
    """A quality figure for a table: n/a where it is undefined (None, or a NaN such as
    lf_z of D = 1)."""
    return f"{'n/a':>9}" if value is None or not math.isfinite(value) else f"{value:9.3e}"


def _print_curve(name, curve, out):
    """A temporal error curve, frame by frame, 8 to a line."""
    for start in range(0, len(curve), 8):
        values = " ".join(_figure(v) for v in curve[start:start + 8])
        print(f"  {name if start == 0 else '':<10} {start:>5}: {values}", file=out)


# The phases of a run in the order they happen (mask.json stores them sorted by name).
PHASES = ("setup", "draw", "start", "reorganise", "clusters", "voids", "frames", "strata",
          "optimise", "total", "engine_wall", "analysis", "writing")
FIGURES = ("lf_xy", "lf_z", "lf_w", "lf_zw", "fast_error_last", "histogram_deviation")


def _stopped(record):
    """Why an optimising run stopped, in words, or None."""
    engine, spec = record.get("engine") or {}, record.get("spec") or {}
    if "stopped" not in engine:
        return None
    why = {"iterations": f"all {spec.get('iterations', '?')} steps done",
           "time_budget": f"the time budget of {spec.get('time_budget', '?')} s was spent",
           "converged": "converged (a window of steps swapped almost nothing)"}
    return f"after {engine.get('steps', '?')} steps: {why.get(engine['stopped'], engine['stopped'])}"


def print_report(record, out=None):
    """Phase times and quality figures, each beside white noise's (record["white"],
    where given), and the error against run time (to out, or the standard output of
    the moment)."""
    out = sys.stdout if out is None else out
    t, q = record.get("timings") or {}, record.get("quality", {})
    white = record.get("white") or {}
    wq, wf = white.get("quality") or {}, white.get("filtered_error") or {}
    spec = record.get("spec", {})
    if spec:
        size = "x".join(str(v) for v in spec.get("size", []))
        print(f"mask      {spec.get('kind')} {size}  key {(record.get('key') or '')[:16]}", file=out)
    if record.get("device"):
        print(f"device    {record['device']}", file=out)
    if _stopped(record):
        print(f"stopped   {_stopped(record)}", file=out)
    for name in [n for n in PHASES if n in t] + [n for n in t if n not in PHASES]:
        print(f"  {name:<19} {t[name]:9.3f} s", file=out)
    beside = (lambda v: " " + _figure(v)) if white else (lambda v: "")  # noqa: E731
    if white:
        print(f"  {'':<19} {'mask':>9} {'white':>9}", file=out)
    for name in FIGURES:
        if name in q:
            print(f"  {name:<19} {_figure(q[name])}{beside(wq.get(name))}", file=out)
    if "fast_error" in q:
        print(f"  {'filters':<19} {FILTER_XY} + {FILTER_Z}", file=out)
    _print_curve("fast_error", q.get("fast_error") or [], out)
    if white:
        _print_curve("white", wq.get("fast_error") or [], out)
    filtered = record.get("filtered_error")
    if filtered:                               # the same under the user's filters
        print(f"  {'filters':<19} {filtered['filter_xy']} + {filtered['filter_z']}", file=out)
        print(f"  {'error_last':<19} {_figure(filtered['error_last'])}{beside(wf.get('error_last'))}",
              file=out)
        if filtered.get("no_figure"):
            print(f"  {'':<19} no figure: {filtered['no_figure']}", file=out)
        _print_curve("error", filtered["error"], out)
        if white:
            _print_curve("white", wf.get("error") or [], out)
    points = (record.get("engine") or {}).get("checkpoints")
    if points:                                 # optimising engines: error against time
        names = ("fast_error_last", "lf_xy", "lf_z") + (("error_last",) if "error_last" in points[0] else ())
        print(f"  {'seconds':>8} {'steps':>7} {'swaps':>8} {'energy':>9} {'fast_err':>9} "
              f"{'lf_xy':>9} {'lf_z':>9}" + (f" {'error':>9}" if len(names) > 3 else ""), file=out)
        for c in points:
            figures = " ".join(_figure(c.get(k)) for k in names)
            print(f"  {c['seconds']:8.3f} {c['steps']:7d} {c['swaps']:8d} {c['energy']:9.6f} {figures}",
                  file=out)
        if white:
            values = dict(wq, error_last=wf.get("error_last"))
            print(f"  {'white':>8} {'':>7} {'':>8} {'':>9} " + " ".join(_figure(values.get(k)) for k in names),
                  file=out)


def _saved_record(path):
    """The mask.json beside a mask (or in its folder), if it is one of ours: (meta path,
    record); else (meta path, None)."""
    meta = path / "mask.json" if path.is_dir() else path.parent / "mask.json"
    if not meta.exists():
        return meta, None
    try:
        saved = json.loads(meta.read_text())
    except (OSError, ValueError) as e:
        raise UsageError(f"path: {meta}: {e}") from None
    ours = isinstance(saved, dict) and (saved.get("spec") or {}).get("kind") in KINDS
    return meta, saved if ours else None


def _read_mask(path, shape=None, kind=None):
    """(mask, four_d, notes, meta, saved) of a mask path: ours decoded by its mask.json,
    another tool's by stbn.foreign (its --shape / --kind)."""
    from stbn import foreign
    if not path.exists():
        raise UsageError(f"path: {path} does not exist")
    meta, saved = _saved_record(path)
    try:
        if saved is None:
            return (*foreign.read(path, shape, kind), meta, None)
        for flag, value in (("--shape", shape), ("--kind", kind)):
            if value is not None:
                raise UsageError(f"{flag}: {meta} gives this mask's size and kind")
        values = np.asarray(foreign.read_values(path), dtype=np.float64)
        foreign.check_finite(values)
    except foreign.BadMask as e:
        raise UsageError(f"path: {path}: {e.message}" if e.field == "path" else str(e)) from None
    except OSError as e:
        raise UsageError(f"path: {e}") from None
    spec = saved["spec"]
    mask = KINDS[spec["kind"]].decode(spec, values if values.ndim > 2 else values[None])
    size = spec.get("size") or []
    if len(size) == 4:                        # a 4-D mask: frames in its frame_order
        if mask.size != math.prod(size):
            raise UsageError(f"path: {mask.size} values do not make the 4-D size {size} of {meta}")
        mask = mask.reshape(tuple(size[::-1]))
    return mask, len(size) == 4, [], meta, saved


def _white(mask, four_d, record):
    """White noise's figures for the same size (analysis.white_like), under the same
    filters as the record's filtered_error."""
    from stbn import analysis
    f = record.get("filtered_error")
    pair = (f["filter_xy"], f["filter_z"]) if f else None
    return analysis.figures(analysis.white_like(mask, four_d), four_d, pair)


def _cmd_generate(args):
    from stbn.generate import generate
    raw = spec_from_args(args.kind, args)
    try:
        spec, key = specs.request(raw)       # fail before any work or file
    except specs.SpecError as e:
        raise flag_error(e, args.kind) from None
    check_output(args.output)
    bar = ProgressBar(enabled=not args.quiet)
    try:
        record = generate(spec, key, args.output, device=args.device, progress=bar, report=args.report)
    finally:
        bar.close()
    t = record["timings"]
    # mask.json counted as fetch counts it: every file of the folder
    print(f"wrote {len(record['files']) + 1} file(s) to {args.output} "
          f"in {t['engine_wall'] + t['analysis'] + t['writing']:.2f} s", file=sys.stderr)
    if args.report:
        mask, four_d = _read_mask(pathlib.Path(args.output))[:2]
        print_report(dict(record, white=_white(mask, four_d, record)))
    return 0


def _cmd_analyze(args):
    from stbn import analysis, filters, foreign
    for flag, text, parse in (("--filter-xy", args.filter_xy, filters.parse_xy),
                              ("--filter-z", args.filter_z, filters.parse_z)):
        try:
            if text is not None:
                parse(text)
        except filters.FilterError as e:
            raise UsageError(f"{flag}: {e}") from None
    shape = None
    if args.shape is not None:
        try:
            shape = foreign.parse_shape(args.shape)
        except ValueError as e:
            raise UsageError(f"--shape: {e}") from None
    if args.plot:                              # before any work: a missing extra is usage
        from stbn import plots
        try:
            plots.pyplot()
        except plots.PlotUnavailable as e:
            raise UsageError(str(e)) from None
        check_output(args.plot, "--plot")
    path = pathlib.Path(args.path)
    mask, four_d, notes, meta, saved = _read_mask(path, shape, args.kind)
    saved = saved or {}
    record = {"spec": saved.get("spec"), "key": saved.get("key"), "timings": saved.get("timings")}
    record = {k: v for k, v in record.items() if v is not None}
    engine = saved.get("engine") or {}
    if four_d:
        for flag, value in (("--filter-xy", args.filter_xy), ("--filter-z", args.filter_z),
                            ("--plot", args.plot)):
            if value is not None:
                raise UsageError(f"{flag}: applies to 3-D masks; this one is 4-D {list(mask.shape[::-1])}")
    spec = record.get("spec") or {}
    pair = (spec.get("filter_xy", "none"), spec.get("filter_z", "none"))   # adapted to these
    try:                                       # before any work: only a hand-edited mask.json
        analysis.as_filters(*pair)
    except filters.FilterError as e:
        raise UsageError(f"{meta}: filter: {e}") from None
    record.update(quality=analysis.quality_4d(mask) if four_d else analysis.quality(mask),
                  shape=list(mask.shape))
    if notes:
        record["notes"] = notes
    asked = args.filter_xy is not None or args.filter_z is not None      # the user's filters
    if asked:
        pair = (args.filter_xy or FILTER_XY, args.filter_z or FILTER_Z)
    if asked or pair != ("none", "none"):
        record["filtered_error"] = analysis.filtered_error(mask, *pair)
    record["white"] = _white(mask, four_d, record)
    if args.plot:
        from stbn import plots
        paths, plot_notes = plots.analysis_figures(
            mask, dict(record, engine=engine), args.plot,
            args.filter_xy or FILTER_XY, args.filter_z or FILTER_Z)
        for line in [f"wrote {p}" for p in paths] + plot_notes:
            print(line, file=sys.stderr)
    if args.json:
        from stbn.masks import json_ready
        json.dump(json_ready(record), sys.stdout, indent=2, allow_nan=False)
        print()
    else:
        print(f"shape     {tuple(record['shape'])}")
        for line in notes:
            print(f"note      {line}")
        print_report(dict(record, engine=engine) if engine else record)
    return 0


def _cmd_points(args):
    from stbn import points
    flag = "--density" if args.fraction is None else "--fraction"   # --density: the old name
    text = args.fraction if args.fraction is not None else args.density
    if text is None:
        raise UsageError("--fraction: required: the share of pixels on per frame, in (0, 1]")
    try:
        density = float(text)
    except ValueError:
        density = float("nan")
    if not 0 < density <= 1:            # also NaN
        raise UsageError(f"{flag}: must be in (0, 1], got {text!r}")
    path = pathlib.Path(args.path)
    if not path.exists():
        raise UsageError(f"path: {path} does not exist")
    out = pathlib.Path(args.output or (path if path.is_dir() else path.parent) / f"points.{args.format}")
    if out.is_dir() or not out.parent.is_dir():
        raise UsageError(f"output: {out} must be a file in an existing folder")
    mask, four_d, notes, _, saved = _read_mask(path)
    kind = (saved or {}).get("spec", {}).get("kind", "scalar")
    if kind != "scalar" or (mask.ndim != 3 and not four_d):
        raise UsageError(f"path: points need a scalar mask, got kind {kind} of shape {mask.shape}")
    for line in notes:
        print(f"stbn: note: {line}", file=sys.stderr)
    frames = mask.reshape(-1, *mask.shape[-2:])
    depth = mask.shape[1] if four_d else frames.shape[0]
    on = points.threshold(frames, density)
    figures = points.quality(on, density, depth)
    points.write_atomic(out, args.format, on, {"mask": str(path), "quality": figures})
    print(f"wrote {figures['points']} points in {figures['frames']} frames to {out}", file=sys.stderr)
    print(f"{'':<10} {'nn_mean':>9} {'nn_min':>9} {'lf_xy':>9} {'gap_mean':>9} {'gap_std':>9} "
          f"{'never_on':>9}   (expected gap 1/P = {figures['gap_expected']:.3g})")
    for name in ("mask", "white"):
        q = figures[name]
        print(f"{name:<10} " + " ".join(_figure(q[k]) for k in
                                        ("nn_mean", "nn_min", "lf_xy", "gap_mean", "gap_std",
                                         "pixels_never_on")))
    return 0


def _cmd_devices(args):
    from stbn.kernels.device import list_devices
    for index, name in list_devices():
        print(f"{index}  {name}")
    return 0


def _add_generate(sub):
    gen = sub.add_parser("generate", help="make a mask on this machine")
    kinds = gen.add_subparsers(dest="kind", required=True, parser_class=Parser)
    for kind in KINDS:
        p = kinds.add_parser(kind, help=PURPOSES[kind], description=PURPOSES[kind])
        add_spec_flags(p, kind)
        p.add_argument("-o", "--output", required=True, help="output folder")
        p.add_argument("--report", action="store_true", help="print phase times and quality")
        p.add_argument("--device", default=None,
                       help="OpenCL device: 'P:D', 'cpu', 'gpu' or part of its name")
        p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
        p.set_defaults(func=_cmd_generate, quick_exit=True)


def _add_analyze(sub):
    ana = sub.add_parser("analyze", help="quality figures of a mask (ours or another tool's)")
    ana.add_argument("path", help="mask folder, .npy or image file")
    ana.add_argument("--json", action="store_true", help="print JSON")
    ana.add_argument("--shape", metavar="WxHxD[xT]", default=None,
                     help="another tool's values in this size (the order of --size; "
                          "with --kind vector, WxHxD and the components last)")
    ana.add_argument("--kind", choices=("scalar", "vector"), default=None,
                     help="how to read another tool's 4-D array: scalar (T, D, H, W) or "
                          "vector (D, H, W, C); without it, a last axis of up to 4 is C")
    ana.add_argument("--filter-xy", metavar="F", default=None,
                     help="also the temporal error under this spatial filter: gauss:SIGMA, "
                          f"box:N, binomial:N or none (default {FILTER_XY})")
    ana.add_argument("--filter-z", metavar="G", default=None,
                     help="... and this temporal filter: ema:ALPHA, box:N, gauss:SIGMA or none "
                          f"(default {FILTER_Z})")
    ana.add_argument("--plot", metavar="DIR", default=None,
                     help="write PNG figures (frame, threshold points, spectra, error curves "
                          "beside the baselines) into DIR; needs stbn[plot]")
    ana.set_defaults(func=_cmd_analyze)


def _add_points(sub):
    pts = sub.add_parser("points", help="per-frame point sets of a thresholded scalar mask")
    pts.add_argument("path", help="mask folder, .npy or image file")
    pts.add_argument("--fraction", metavar="P", default=None,
                     help="share of pixels on per frame: those with value < P, P in (0, 1] "
                          "(required)")
    pts.add_argument("--density", metavar="P", default=None, help=argparse.SUPPRESS)  # old name
    pts.add_argument("--format", default="csv", choices=("csv", "npy", "json"),
                     help="csv: frame,x,y rows; npy: int64 (N, 3) rows; json: frames of [x, y] "
                          "with the figures (default csv)")
    pts.add_argument("-o", "--output", default=None,
                     help="output file (default points.FORMAT beside the mask)")
    pts.set_defaults(func=_cmd_points)


def _add_devices(sub):
    dev = sub.add_parser("devices", help="list OpenCL devices")
    dev.set_defaults(func=_cmd_devices)


def _add_remote(sub):        # serve, request, status, fetch, cancel
    from stbn.client import remote
    remote.register(sub)


def _add_scene(sub):         # scene plan, build, request
    from stbn.client import scene_cli
    scene_cli.register(sub)


def _add_evaluate(sub):      # evaluate dither / ao
    from stbn.client import evaluate
    evaluate.register(sub)


# Each command with the function that adds it (and the others it adds), in --help order.
COMMANDS = {"generate": _add_generate, "analyze": _add_analyze, "points": _add_points,
            "devices": _add_devices, "serve": _add_remote, "worker": _add_remote,
            "request": _add_remote, "status": _add_remote, "fetch": _add_remote,
            "cancel": _add_remote, "scene": _add_scene, "evaluate": _add_evaluate}


def build_parser(command=None):
    """The `stbn` parser; with a known command, only the part that parses it (the others
    import the service, scene and evaluation modules: ~30 ms of a short run)."""
    import stbn
    parser = Parser(prog="stbn", description="Spatiotemporal blue-noise masks.")
    parser.add_argument("--version", action="version",
                        version=f"stbn {stbn.__version__} (engine {stbn.ENGINE_VERSION})")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    adders = [COMMANDS[command]] if command in COMMANDS else COMMANDS.values()
    for add in dict.fromkeys(adders):
        add(sub)
    return parser


def main(argv=None, quick_exit=False):
    """Run one command; returns its exit code. quick_exit (the console script): after a
    command that sets it (generate) has published its files, leave with os._exit: the
    OpenCL runtime's and the interpreter's teardown (~40 ms of a 1.5 s generate) has
    nothing left to keep."""
    from stbn.kernels.device import DeviceError
    argv = sys.argv[1:] if argv is None else list(argv)
    args = None
    try:
        args = build_parser(argv[0] if argv else None).parse_args(argv)
        code = args.func(args)
    except (UsageError, specs.SpecError, DeviceError) as e:
        typed = isinstance(e, DeviceError) and getattr(args, "device", None) is not None
        print(f"stbn: error: {'--' if typed else ''}{e}", file=sys.stderr)   # --device: ...
        return 2
    except KeyboardInterrupt:
        print("stbn: interrupted", file=sys.stderr)
        return 130
    except Exception as e:   # one line, not a traceback; the work failed
        print(f"stbn: failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    if quick_exit and getattr(args, "quick_exit", False):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


class _UntilGone:
    """A standard stream that, once its reader has gone (`stbn generate --report | head`),
    sends the rest to /dev/null: the command still finishes, publishes its files and
    returns its own code, with no BrokenPipeError, whether or not the stream is buffered."""

    def __init__(self, stream):
        self._stream = stream

    def _gone(self):
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, self._stream.fileno())
        os.close(null)

    def write(self, text):
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            self._gone()
            return len(text)

    def flush(self):
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._gone()
            self._stream.flush()       # what was left in the buffer, now to /dev/null

    def __getattr__(self, name):
        return getattr(self._stream, name)


def console():
    """The `stbn` console script."""
    # A stream the shell closed (`>&-`) is None here: /dev/null stands in for it.
    sys.stdout, sys.stderr = (_UntilGone(open(os.devnull, "w") if s is None else s)
                              for s in (sys.stdout, sys.stderr))
    sys.exit(main(quick_exit=True))


if __name__ == "__main__":
    # Run the installed module's main so that its exception classes are the ones that
    # stbn.client.remote raises (under -m this file is also loaded as __main__).
    from stbn.client.cli import console as installed_console
    installed_console()
