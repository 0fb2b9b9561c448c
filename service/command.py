"""`stbn serve`: its flags and their checks. It lives with the service, not the client;
a bad setting is a ConfigError, which the `stbn` command shows as one line (exit 2)."""
import os
import pathlib

from stbn.service import config


def register(sub):
    """Add `serve` to the `stbn` subcommands."""
    d = config.Config(cache_dir=pathlib.Path("."))
    srv = sub.add_parser("serve", help="run the mask service (REST API, queue, shared cache)")
    srv.add_argument("--host", default=d.host, help=f"address to bind (default {d.host})")
    srv.add_argument("--port", type=int, default=d.port, help=f"port (default {d.port})")
    srv.add_argument("--cache", default=None, help="cache folder (default: the user cache folder)")
    srv.add_argument("--workers", type=int, default=None, help=f"worker processes (default {d.workers})")
    srv.add_argument("--api-only", action="store_true",
                     help="run no workers here: another `stbn serve` on the same --cache runs the jobs")
    srv.add_argument("--cache-max-bytes", type=config.parse_bytes, default=None, metavar="BYTES",
                     help="evict least recently used masks above this many bytes (K/M/G/T suffixes: 1G)")
    srv.add_argument("--token-file", default=None, help="accepted bearer tokens, one per line (also $STBN_TOKENS)")
    srv.add_argument("--insecure", action="store_true", help="allow a non-loopback address without tokens")
    srv.add_argument("--lease-seconds", type=float, default=d.lease_s,
                     help=f"a job whose worker is silent this long is run again (default {d.lease_s:g})")
    srv.add_argument("--max-voxels", type=int, default=d.max_voxels, help=f"largest W*H*D (default {d.max_voxels})")
    srv.add_argument("--max-sigma", type=float, default=d.max_sigma, help=f"largest sigma (default {d.max_sigma:g})")
    srv.add_argument("--max-iterations", type=int, default=d.max_iterations,
                     help=f"largest iterations, for kinds that have them (default {d.max_iterations})")
    srv.add_argument("--max-queue", type=int, default=d.max_queue,
                     help=f"queued + running jobs before 503 (default {d.max_queue})")
    srv.add_argument("--image-dir", default=None,
                     help="folder of environment maps that envmap requests may name (default: none)")
    srv.add_argument("--client-timeout", type=float, default=d.client_timeout,
                     help="seconds a client has to send a whole request, head and body "
                          f"(default {d.client_timeout:g}; then 408)")
    srv.add_argument("--broker", default=os.environ.get("STBN_BROKER"),
                     help="redis://[:PASSWORD@]HOST:PORT/DB (also $STBN_BROKER): run jobs as Celery tasks on `stbn worker` processes, "
                          "with the job state in Redis, shared by every API replica (default: the "
                          "embedded SQLite queue and --workers local processes)")
    srv.add_argument("--visibility-timeout", type=float, default=d.visibility_timeout,
                     help="with --broker: a task a worker has not finished this long after it took it "
                          f"(it died) is delivered again (default {d.visibility_timeout:g})")
    srv.add_argument("--verify-uploads", type=int, default=d.verify_uploads, metavar="N",
                     help="make 1 in N masks that `stbn worker --server` uploads again here and "
                          "refuse one whose bytes differ (default 0: never)")
    srv.set_defaults(func=_cmd_serve)

    wrk = sub.add_parser("worker", help="run jobs of a `stbn serve --broker` service (any machine)")
    wrk.add_argument("--broker", default=os.environ.get("STBN_BROKER"),
                     help="the service's redis://[:PASSWORD@]HOST:PORT/DB (also $STBN_BROKER)")
    dest = wrk.add_mutually_exclusive_group(required=True)
    dest.add_argument("--server", help="the service's URL: finished masks are uploaded to it")
    dest.add_argument("--cache", help="the service's cache folder, mounted here: written directly")
    wrk.add_argument("--token", default=None, help="bearer token for --server (default $STBN_TOKEN)")
    wrk.add_argument("--lease-seconds", type=float, default=d.lease_s,
                     help=f"as the service's (default {d.lease_s:g})")
    wrk.add_argument("--visibility-timeout", type=float, default=d.visibility_timeout,
                     help=f"as the service's (default {d.visibility_timeout:g})")
    wrk.add_argument("--cache-max-bytes", type=config.parse_bytes, default=None, metavar="BYTES",
                     help="with --cache: as the service's")
    wrk.add_argument("--image-dir", default=None, help="as the service's: envmap images are read from here")
    wrk.set_defaults(func=_cmd_worker)


def _celery_installed():
    """--broker needs the celery extra; without it, one line naming it (exit 2)."""
    try:
        import celery, kombu, redis  # noqa: F401, E401
    except ModuleNotFoundError:
        raise config.ConfigError("--broker needs Celery and redis: pip install 'stbn[celery]'") from None


def _cmd_serve(args):
    from stbn.service.server import run
    if args.broker:
        _celery_installed()
    cfg = config.Config(
        cache_dir=(pathlib.Path(args.cache) if args.cache else config.default_cache_dir()).absolute(),
        host=args.host, port=args.port, max_bytes=args.cache_max_bytes, api_only=args.api_only,
        workers=args.workers if args.workers is not None else 0 if args.api_only else config.Config.workers,
        tokens=config.load_tokens(args.token_file), insecure=args.insecure,
        lease_s=args.lease_seconds, max_voxels=args.max_voxels, max_sigma=args.max_sigma,
        max_iterations=args.max_iterations, max_queue=args.max_queue,
        image_dir=pathlib.Path(args.image_dir).absolute() if args.image_dir else None,
        client_timeout=args.client_timeout, broker=args.broker,
        visibility_timeout=args.visibility_timeout, verify_uploads=args.verify_uploads)
    cfg.check()
    return run(cfg)


def _cmd_worker(args):
    import logging
    import sys
    if not args.broker:
        raise config.ConfigError("--broker: required (or $STBN_BROKER): the service's redis://HOST:PORT/DB")
    config.check_broker(args.broker, args.visibility_timeout, args.lease_seconds)
    _celery_installed()
    if not 1 <= args.lease_seconds <= 86400:
        raise config.ConfigError(f"--lease-seconds: must be in [1, 86400], got {args.lease_seconds:g}")
    if args.server and not args.server.startswith(("http://", "https://")):
        raise config.ConfigError(f"--server: must be an http:// or https:// URL, got {args.server!r}")
    if args.cache_max_bytes is not None and not args.cache:
        raise config.ConfigError("--cache-max-bytes: needs --cache")
    if args.image_dir:
        if not os.path.isdir(args.image_dir):
            raise config.ConfigError(f"--image-dir: {args.image_dir} is not a folder")
        os.chdir(args.image_dir)      # as `stbn serve`: specs name images relative to it
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="stbn worker: %(levelname)s %(name)s: %(message)s")
    from stbn.service.tasks import run_worker, uploader
    cache = upload = None
    if args.cache:
        from stbn.service.cache import Cache
        cache = Cache(pathlib.Path(args.cache).absolute())
    else:
        upload = uploader(args.server, args.token or os.environ.get("STBN_TOKEN"))
    run_worker(args.broker, args.visibility_timeout, args.lease_seconds, cache, upload, args.cache_max_bytes)
    return 0
