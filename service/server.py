"""`stbn serve`: the API on uvicorn in this process, jobs in worker processes."""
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
        uvicorn.run(app, host=cfg.host, port=cfg.port, log_level="warning", access_log=False)
    finally:
        runner.stop()


def _exit(signum, frame):
    raise SystemExit(0)
