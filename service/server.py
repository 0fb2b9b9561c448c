"""`stbn serve`: the API on uvicorn in this process, jobs in worker processes."""
import resource
import shutil
import signal
import sys
import time

from stbn.service.cache import Cache
from stbn.service.store import Store
from stbn.service.worker import LocalRunner


def run(cfg):
    """Serve until interrupted (cfg is a checked Config)."""
    import uvicorn
    from stbn.service.api import create_app
    from stbn.service.http import guarded_protocol
    cache = Cache(cfg.cache_dir)
    for leftover in cache.trash.iterdir():        # removals cut short by a crash
        shutil.rmtree(leftover, ignore_errors=True)
    store = Store(cache.root / "queue.sqlite3")
    if cfg.max_bytes is not None:                 # a smaller limit than last time
        cache.evict(store, cfg.max_bytes, time.time() - cfg.lease_s)
    runner = LocalRunner(cache.root, cfg.workers, cfg.lease_s, cfg.max_bytes)
    # uvicorn re-raises the SIGTERM it caught once it has shut down; exit through
    # `finally` then, so the workers give their jobs back instead of being orphaned.
    signal.signal(signal.SIGTERM, _exit)
    runner.start()
    try:
        app = create_app(cfg, store, cache, runner)
        print(f"stbn serve: http://{cfg.host}:{cfg.port}  cache {cache.root}  "
              f"workers {cfg.workers}", file=sys.stderr, flush=True)
        uvicorn.run(app, host=cfg.host, port=cfg.port, log_level="warning", access_log=False,
                    http=guarded_protocol(cfg.client_timeout, MAX_HEAD, max_connections()),
                    timeout_keep_alive=5)
    finally:
        runner.stop()


MAX_HEAD = 16 * 1024       # request line and headers, as most servers allow
FD_RESERVE = 200           # descriptors kept for SQLite (per thread), logs and the like


def max_connections():
    """Connections to hold at once: each may need a socket and an open file, and the
    rest of the process needs FD_RESERVE. The soft limit is raised to the hard one."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = 1 << 16 if hard == resource.RLIM_INFINITY else min(hard, 1 << 16)
    if soft < target:
        resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
        soft = target
    return max(8, min(4096, (soft - FD_RESERVE) // 2))


def _exit(signum, frame):
    raise SystemExit(0)
