"""`stbn evaluate dither [IMAGE]` and `stbn evaluate ao`: rendered error per frame of
the baselines and STBN (stbn.evaluate), printed and, with --plot, drawn."""
import pathlib
import re
import sys
import tempfile
import time

import numpy as np

from stbn import evaluate as ev

FILTERED = {"filter_xy": f"gauss:{ev.BLUR_SIGMA}", "filter_z": f"ema:{ev.ALPHA}"}


DEFAULTS = {"size": "64x64x32", "frames": 64}
QUICK = {"size": "32x32x16", "frames": 32}     # --quick: a first look in a few minutes


def _masks(specs, seed, device, note):
    """name -> values of each spec (via stbn.generate, as any mask); a spec that
    generate() refuses (e.g. over the work bound at a large --size) is skipped with a note.
    Says up front what the masks will take (kinds.estimated_seconds, the 2-core CI
    machine's rates) and then each mask as it starts."""
    from stbn.generate import generate
    from stbn.kinds import estimated_seconds
    from stbn.masks import load_mask
    from stbn.spec import SpecError, request
    made = []
    for name, spec in specs:
        try:
            made.append((name, *request(dict(spec, seed=spec.get("seed", 0) + seed, format="npy"))))
        except SpecError as e:
            note(f"skipped {name}: {e}")
    seconds = [estimated_seconds(spec) for _, spec, _ in made]
    note(f"making {len(made)} masks: about {_duration(sum(seconds))} on an idle 2-core CPU")
    out = {}
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="stbn-evaluate-") as tmp:
        for i, ((name, spec, key), estimate) in enumerate(zip(made, seconds)):
            note(f"  mask {i + 1}/{len(made)} {name} (about {_duration(estimate)}; "
                 f"{_duration(time.monotonic() - t0)} so far)")
            generate(spec, key, pathlib.Path(tmp) / str(i), device=device)
            out[name] = load_mask(pathlib.Path(tmp) / str(i))
    note(f"  masks made in {_duration(time.monotonic() - t0)}")
    return out


def _duration(seconds):
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min"


def _dither_runs(args, note):
    size = args.size
    photo = ev.load_photo(args.image, size)
    note(f"image {args.image}: {photo.shape[1]}x{photo.shape[0]} px, mask {'x'.join(map(str, size))}")
    masks = _masks([(k, {"kind": k, "size": size}) for k in ("white", "bn2d", "bn2d-golden")]
                   + [("stbn", {"kind": "scalar", "size": size}),
                      ("stbn filter-adapted", {"kind": "scalar", "size": size, **FILTERED})],
                   args.seed, args.device, note)
    return {name: (lambda moving, images=None, m=m: ev.dither_curve(photo, m, args.frames, moving,
                                                                    args.blur, args.alpha, images))
            for name, m in masks.items()}


def _ao_runs(args, note):
    size = args.size
    shape = ev.scene_shape(size)
    hf = ev.height_field(shape)
    note(f"scene: height field {shape[1]}x{shape[0]} px, reference {ev.AO_STRATA}^2 "
         f"stratified rays per pixel")
    reference = ev.ao_reference(hf)
    cosine = {"kind": "cosine", "size": size}
    if args.time_budget:
        cosine["time_budget"] = args.time_budget
    pairs = [(f"{k}{i}", {"kind": k, "size": size, "seed": i})
             for k in ("bn2d", "bn2d-golden", "scalar") for i in (0, 1)]
    masks = _masks([("white", dict(cosine, iterations=0, start="random", time_budget=0))] + pairs
                   + [("stbn cosine", cosine), ("stbn cosine filter-adapted", dict(cosine, **FILTERED))],
                   args.seed, args.device, note)
    dirs = {"white": masks.pop("white")}
    for k, label in (("bn2d", "bn2d (2 masks)"), ("bn2d-golden", "bn2d-golden (2 masks)"),
                     ("scalar", "stbn scalar (2 masks)")):
        dirs[label] = ev.cosine_directions(masks.pop(f"{k}0"), masks.pop(f"{k}1"))
    dirs.update(masks)
    return {name: (lambda moving, images=None, d=d: ev.ao_curve(hf, reference, d, args.frames, moving,
                                                                args.blur, args.alpha, images))
            for name, d in dirs.items()}


def _table(curves, depth, out):
    frames = len(next(iter(curves.values())))
    marks = sorted({f for f in (0, 7, 15, 31, 63, frames - 1) if f < frames})
    head = " ".join(f"{'@' + str(f + 1):>9}" for f in marks)
    print(f"  {'mask':<28} {head} {'mean last D':>11}", file=out)
    for name, c in curves.items():
        cells = " ".join(f"{c[f]:9.3e}" for f in marks)
        print(f"  {name:<28} {cells} {np.mean(c[-min(depth, frames):]):11.3e}", file=out)


def _cmd_evaluate(args):
    from stbn.client.common import UsageError, check_output
    from stbn.fields import SpecError, check_size
    if args.quick:
        for flag, value in (("--size", args.size), ("--frames", args.frames)):
            if value is not None:
                raise UsageError(f"--quick: sets --size {QUICK['size']} and --frames "
                                 f"{QUICK['frames']}; give it or {flag}, not both")
    chosen = QUICK if args.quick else DEFAULTS
    args.size = chosen["size"] if args.size is None else args.size
    args.frames = chosen["frames"] if args.frames is None else args.frames
    try:
        args.size = check_size(args.size)
    except SpecError as e:
        raise UsageError(f"--size: {e.message}") from None
    if len(args.size) != 3:
        raise UsageError(f"--size: must be WxHxD (a 3-D mask), got {'x'.join(map(str, args.size))}")
    if not 1 <= args.frames <= 4096:
        raise UsageError(f"--frames: must be an integer in [1, 4096], got {args.frames}")
    if not (0 < args.alpha <= 1) or not (0 <= args.blur <= 64):
        raise UsageError("--alpha must be in (0, 1] and --blur in [0, 64]")
    if args.plot:
        from stbn import plots
        try:
            plots.pyplot()
        except plots.PlotUnavailable as e:
            raise UsageError(str(e)) from None
        check_output(args.plot, "--plot")
    note = lambda line: print(line, file=sys.stderr)  # noqa: E731
    try:
        runs = (_dither_runs if args.scene == "dither" else _ao_runs)(args, note)
    except ev.EvaluateError as e:
        raise UsageError(str(e)) from None
    print(f"{args.scene}: RMSE per frame after a Gaussian blur (sigma {args.blur:g}) and an "
          f"EMA (alpha {args.alpha:g}), {args.frames} frames")
    done, total, t0 = 0, 2 * len(runs), time.monotonic()
    for moving in (False, True):
        curves, written = {}, []
        for name, run in runs.items():       # the curves: an estimate from those done
            images = {} if args.plot else None
            curves[name] = run(moving, images)
            if args.plot:
                written += _write_images(args, name, moving, images, first=not written and not moving)
            done += 1
            spent = time.monotonic() - t0
            note(f"  curve {done}/{total} {name}, {'moving' if moving else 'still'}: "
                 f"{_duration(spent)} so far, about {_duration(spent / done * (total - done))} left")
        camera = f"moving camera ({ev.MOTION[0]}, {ev.MOTION[1]}) px/frame" if moving else "still camera"
        print(camera)
        _table(curves, args.size[2], sys.stdout)
        if args.plot:
            from stbn import plots
            path = plots.curves_figure(curves, pathlib.Path(args.plot) /
                                       f"{args.scene}_{'moving' if moving else 'still'}.png",
                                       f"{args.scene}, {camera}", ylabel="RMSE")
            note(f"wrote {path} (the curves) and in {args.plot}: {', '.join(written)}")
    return 0


def _slug(name):
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def _write_images(args, name, moving, images, first):
    """The images a curve compares, as linear 8-bit PNGs in the --plot folder: the
    reference (once), frame 1's unfiltered estimate (still camera only: frame 1 is the
    same on both) and the filtered image after the last frame, whose RMSE ends the
    curve. Returns the names written."""
    from stbn.masks import write_image
    folder, scene = pathlib.Path(args.plot), args.scene
    shown = [] if not first else [(f"{scene}_reference.png", images["target"])]
    if not moving:
        shown.append((f"{scene}_{_slug(name)}_frame1.png", images["first"]))
    shown.append((f"{scene}_{_slug(name)}_{'moving' if moving else 'still'}_frame{args.frames}.png",
                  images["last"]))
    folder.mkdir(parents=True, exist_ok=True)
    for file, image in shown:
        image = np.clip(image, 0.0, 1.0)
        write_image(folder / file, image if image.ndim == 3 else image[..., None])
    return [file for file, _ in shown]


def register(sub):
    from stbn.client.common import Parser
    p = sub.add_parser("evaluate", help="rendered error per frame: dithering or AO under TAA")
    scenes = p.add_subparsers(dest="scene", required=True, parser_class=Parser)
    for scene, text in (("dither", "dither a photograph to 1 bit per channel"),
                        ("ao", "ray-marched ambient occlusion of a height field, 1 spp")):
        s = scenes.add_parser(scene, help=text)
        if scene == "dither":
            s.add_argument("image", nargs="?", default=ev.IMAGES[0],
                           help=f"image file, or one of {', '.join(ev.IMAGES)} "
                                f"(scikit-image's; default {ev.IMAGES[0]})")
        s.add_argument("--size", default=None, metavar="WxHxD",
                       help=f"mask size (default {DEFAULTS['size']})")
        s.add_argument("--frames", type=int, default=None, metavar="N",
                       help=f"frames (default {DEFAULTS['frames']})")
        s.add_argument("--quick", action="store_true",
                       help=f"a first look: --size {QUICK['size']} --frames {QUICK['frames']}")
        s.add_argument("--seed", type=int, default=0, metavar="N", help="mask seed offset")
        s.add_argument("--blur", type=float, default=ev.BLUR_SIGMA, metavar="S",
                       help=f"Gaussian blur sigma in px (default {ev.BLUR_SIGMA})")
        s.add_argument("--alpha", type=float, default=ev.ALPHA, metavar="A",
                       help=f"EMA weight of the new frame (default {ev.ALPHA})")
        if scene == "ao":
            s.add_argument("--time-budget", type=float, default=0, metavar="SECONDS",
                           help="optimisation budget of the cosine STBN mask (0: its default steps)")
        s.add_argument("--plot", metavar="DIR", default=None, help="write the curves as PNGs (stbn[plot])")
        s.add_argument("--device", default=None, help="OpenCL device for the masks")
        s.set_defaults(func=_cmd_evaluate)
