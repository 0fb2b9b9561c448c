"""`stbn scene plan | build | request`: every mask a scene samples, from one manifest.

plan prints what would be made and why; build makes the masks here; request has a
service make them (each cached under its own key) and downloads them. Both then write
the same engine textures and scene.json. Exit codes as for the other commands: 2 for a
bad manifest (one line naming the pass and the field, nothing written).
"""
import argparse
import json
import os
import pathlib
import sys
import tempfile
import time

from stbn import scene
from stbn.spec import SpecError
from stbn.client.common import ProgressBar, UsageError, check_output


def _fields_help():
    lines = ["manifest fields (TOML, or the same structure as JSON; unknown fields are errors):"]
    for name, default, meaning in scene.TOP_FIELDS:
        lines.append(f"  {name:<10} {meaning}" + ("" if default is None else f" (default {default})"))
    lines.append("each [[pass]]:")
    for name, default, meaning in scene.PASS_FIELDS:
        lines.append(f"  {name:<10} {meaning}" + ("" if default is None else f" (default {default})"))
    lines.append("rules: depth follows filter_z (ema: the frames holding 95% of its weight, box/gauss: "
                 "their taps, none: 1), rounded up to a power of two; only the sampling's components "
                 "are stored (envmap: plus its pdf, R32F), in the smallest format keeping `bits`; "
                 "masks of one size, depth and format share textures; identical masks are stored "
                 "once (other readers get an offset).")
    return "\n".join(lines)


def _plan(path):
    """The plan of a manifest file; its passes' images are relative to its folder."""
    return scene.plan(scene.parse(scene.load(path)), scene.local_images(pathlib.Path(path).parent))


def _cmd_plan(args):
    plan = _plan(args.file)
    if args.json:
        json.dump(plan, sys.stdout, indent=2)
        print()
    else:
        from stbn.scene_output import describe
        print("\n".join(describe(plan)))
    return 0


def _naming(bar, member, members, quiet):
    """The progress of one member's mask, its phases named after the passes that read
    it (a line to say which is being made, even where stderr is a log)."""
    label = ", ".join(member["readers"])
    if not quiet:
        print(f"stbn: mask {members[member['key']] + 1}/{len(members)} for {label}", file=sys.stderr,
              flush=True)
    return lambda phase, done, total: bar(f"{label}: {phase}", done, total)


CACHE_ENV = "STBN_CACHE_DIR"
CACHE_MAX_BYTES = "1G"          # --cache-max-bytes's default
STALE_SECONDS = 3600            # a staging folder not written for this long was left by a crash


def member_cache(args):
    """The Cache that `scene build` keeps its members in (None with --no-cache): --cache,
    else $STBN_CACHE_DIR, else the user cache folder's masks/. Its entries are the
    service's (stbn.service.cache): one folder per mask key, published by one rename,
    each file's sha256 in its mask.json."""
    from stbn.service.cache import Cache
    from stbn.service.config import default_cache_dir
    if args.no_cache:
        return None
    if args.cache is not None:
        source, path = "--cache", args.cache
    elif os.environ.get(CACHE_ENV):           # empty: unset, as for the XDG variables
        source, path = CACHE_ENV, os.environ[CACHE_ENV]
    else:
        source, path = "the user cache folder", default_cache_dir("masks")
    if str(path) == "":
        raise UsageError(f"{source}: must name a folder, got ''")
    path = pathlib.Path(path).absolute()
    try:
        cache = Cache(path)
        if not os.access(cache.entries, os.W_OK | os.X_OK):
            raise PermissionError(13, "Permission denied")
    except OSError as e:
        raise UsageError(f"{source}: cannot keep masks in {path}: {e.strerror or e} "
                         "(--cache DIR another folder, or --no-cache)") from None
    return cache


def _cached(cache, member, note):
    """The member's folder in the cache if it holds it whole and checked, else None
    (a damaged entry is thrown away, to be made again)."""
    key = member["key"]
    if not cache.entry(key).exists():
        return None
    if cache.sealed(key, member["spec"]) is None:
        note(f"stbn: the cached mask {key[:12]} failed its check (sha256 or record): making it again")
        cache.discard(key)
        return None
    os.utime(cache.entry(key))              # its last use, for trim()
    return cache.entry(key)


def _cmd_build(args):
    from stbn.generate import generate
    from stbn.scene_output import build, member_values
    from stbn.service.config import parse_bytes
    plan = _plan(args.file)                 # fails before any work or file
    check_output(args.output)
    try:
        max_bytes = parse_bytes(args.cache_max_bytes)
    except argparse.ArgumentTypeError as e:
        raise UsageError(f"--cache-max-bytes: {e}") from None
    cache = member_cache(args)
    bar = ProgressBar(enabled=not args.quiet)
    t0 = time.perf_counter()
    members = {m["key"]: i for i, m in enumerate(plan["members"])}
    made, reused = [], []
    note = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    with tempfile.TemporaryDirectory(prefix="stbn-scene-") as tmp:
        def values_of(member):
            folder = cache and _cached(cache, member, note)
            if folder:
                reused.append(member["key"])
                if not args.quiet:
                    note(f"stbn: mask {members[member['key']] + 1}/{len(members)} for "
                         f"{', '.join(member['readers'])}: from the cache")
                return member_values(folder, member)
            folder = cache.entry(member["key"]) if cache else pathlib.Path(tmp) / member["key"]
            progress = _naming(bar, member, members, args.quiet)
            try:
                generate(member["spec"], member["key"], folder, device=args.device, progress=progress)
            except SpecError as e:            # e.g. a filter the engines cannot adapt to yet
                raise scene.SceneError(f"pass {member['readers'][0]}: {e.field}", str(e).split(": ", 1)[1]) from None
            made.append(member["key"])
            return member_values(folder, member)
        try:
            record = build(plan, args.output, values_of)
        finally:
            bar.close()
            if cache:
                cache.trim(max_bytes, keep=set(members), stale_before=time.time() - STALE_SECONDS)
    kept = f" (cache {cache.root})" if cache else " (no cache)"
    print(f"wrote {sum(len(t['files']) for t in record['textures'])} texture file(s), "
          f"{len(record['shaders'])} shader files and scene.json to {args.output} "
          f"in {time.perf_counter() - t0:.2f} s; masks: {len(made)} made, {len(reused)} from "
          f"the cache{kept}", file=sys.stderr)
    return 0


def _cmd_request(client, args):
    from stbn.client import remote
    from stbn.scene_output import build, member_values
    raw = scene.load(args.file)
    parsed = scene.parse(raw)               # the same one-line errors, before any I/O;
    local = [p for p in parsed["passes"] if p["image"] is None]   # images are the server's
    if local:
        scene.plan({**parsed, "passes": local})
    check_output(args.output)
    deadline = time.monotonic() + args.timeout
    while True:
        response = client.post("/scenes", json=raw)
        if response.status_code != 503:
            body = remote._check(response)
            break
        if time.monotonic() > deadline:
            raise remote.JobEnded("timeout: the service stayed busy (raise --timeout)")
        time.sleep(remote._retry_after(response))
    bar = ProgressBar(enabled=not args.quiet)
    members = {m["key"]: i for i, m in enumerate(body["plan"]["members"])}
    with tempfile.TemporaryDirectory(prefix="stbn-scene-") as tmp:
        def values_of(member):
            key = member["key"]
            progress = _naming(bar, member, members, args.quiet)
            try:
                # Asked for again rather than looked up: a member evicted since the scene
                # was posted (an older mask on a small cache) is made again.
                remote.fetch(client, lambda: client.post("/masks", json=member["spec"]),
                             deadline, progress, pathlib.Path(tmp) / key)
            except remote.JobEnded as e:
                raise remote.JobEnded(f"pass {member['readers'][0]}: {e}") from None
            return member_values(pathlib.Path(tmp) / key, member)
        try:
            record = build(body["plan"], args.output, values_of)
        finally:
            bar.close()
    print(f"wrote {sum(len(t['files']) for t in record['textures'])} texture file(s), "
          f"{len(record['shaders'])} shader files and scene.json to {args.output}", file=sys.stderr)
    print(f"scene {body['key']}")                       # the keys, each with what it is
    for m in body["plan"]["members"]:
        print(f"mask  {m['key']}  {', '.join(m['readers'])}")
    return 0


def register(sub):
    """Add `scene plan|build|request` to the `stbn` subcommands."""
    from stbn.client import remote
    top = sub.add_parser("scene", help="all masks of a scene from one manifest, as engine textures")
    cmds = top.add_subparsers(dest="scene_command", required=True, parser_class=type(top))
    fmt = argparse.RawDescriptionHelpFormatter
    for name, helptext in (("plan", "print each mask, why its size, depth, channels and bits, its "
                                    "bytes, and what is left out or shared"),
                           ("build", "make the scene's masks here and write its textures"),
                           ("request", "have a service make (or find) the masks, then write the textures")):
        p = cmds.add_parser(name, help=helptext, description=helptext, epilog=_fields_help(),
                            formatter_class=fmt)
        p.add_argument("file", help="scene manifest (.toml, or .json)")
        if name == "plan":
            p.add_argument("--json", action="store_true", help="print the plan as JSON")
            p.set_defaults(func=_cmd_plan)
            continue
        p.add_argument("-o", "--output", required=True, help="output folder")
        p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
        if name == "build":
            p.add_argument("--device", default=None, help="OpenCL device (as for generate)")
            where = p.add_mutually_exclusive_group()
            where.add_argument("--cache", default=None, metavar="DIR",
                               help=f"folder keeping the masks made, by key, for the next build "
                                    f"(default ${CACHE_ENV}, else $XDG_CACHE_HOME/stbn/masks or "
                                    f"~/.cache/stbn/masks)")
            where.add_argument("--no-cache", action="store_true",
                               help="make every mask, keep none")
            p.add_argument("--cache-max-bytes", default=CACHE_MAX_BYTES, metavar="BYTES",
                           help=f"least recently used masks go beyond this (K/M/G/T: powers of "
                                f"1024; default {CACHE_MAX_BYTES})")
            p.set_defaults(func=_cmd_build)
        else:
            remote._client_flags(p)
            p.add_argument("--timeout", type=float, default=3600.0, help="seconds to wait for the masks")
            p.set_defaults(func=remote._remote(_cmd_request))
    return top
