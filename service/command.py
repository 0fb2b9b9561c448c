"""`stbn serve`: its flags and their checks. It lives with the service, not the client;
a bad setting is a ConfigError, which the `stbn` command shows as one line (exit 2)."""
import pathlib

from stbn.service import config


def register(sub):
    """Add `serve` to the `stbn` subcommands."""
    d = config.Config(cache_dir=pathlib.Path("."))
    srv = sub.add_parser("serve", help="run the mask service (REST API, queue, shared cache)")
    srv.add_argument("--host", default=d.host, help=f"address to bind (default {d.host})")
    srv.add_argument("--port", type=int, default=d.port, help=f"port (default {d.port})")
    srv.add_argument("--cache", default=None, help="cache folder (default: the user cache folder)")
    srv.add_argument("--workers", type=int, default=d.workers, help=f"worker processes (default {d.workers})")
    srv.add_argument("--cache-max-bytes", type=int, default=None, help="evict least recently used masks above this")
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
    srv.set_defaults(func=_cmd_serve)


def _cmd_serve(args):
    from stbn.service.server import run
    cfg = config.Config(
        cache_dir=(pathlib.Path(args.cache) if args.cache else config.default_cache_dir()).absolute(),
        host=args.host, port=args.port, workers=args.workers, max_bytes=args.cache_max_bytes,
        tokens=config.load_tokens(args.token_file), insecure=args.insecure,
        lease_s=args.lease_seconds, max_voxels=args.max_voxels, max_sigma=args.max_sigma,
        max_iterations=args.max_iterations, max_queue=args.max_queue,
        image_dir=pathlib.Path(args.image_dir).absolute() if args.image_dir else None,
        client_timeout=args.client_timeout)
    cfg.check()
    run(cfg)
    return 0
