"""`stbn serve`: the API on uvicorn in this process, jobs in worker processes."""
import gc
import logging
import os
import pathlib
import resource
import signal
import sqlite3
import sys
import threading
import time

from stbn.service.cache import Cache
from stbn.service.store import Store
from stbn.service.worker import LocalRunner

log = logging.getLogger("stbn.service")


def run(cfg):
    """Serve until interrupted (cfg is a checked Config); the exit code: 0, or 3 when
    the broker cannot be reached at the start (as the client's code for a server)."""
    import uvicorn
    from stbn.service.api import create_app
    from stbn.service.http import guarded_protocol
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="stbn serve: %(levelname)s %(name)s: %(message)s")
    cache = Cache(pathlib.Path(cfg.cache_dir).absolute())
    if cfg.image_dir is not None:
        # The service and its workers run in the image folder: envmap specs name their
        # image relative to it (config.server_image), so that no spec, key, record or
        # answer holds a path of this machine.
        os.chdir(cfg.image_dir)
    if cfg.broker:
        from stbn.service.redis_store import RedisStore
        from stbn.service.tasks import CeleryRunner
        store = RedisStore(cfg.broker)
        try:
            store.check()
        except store.unavailable as e:
            print(f"stbn: error: --broker: cannot reach {_redacted(cfg.broker)} ({type(e).__name__}: {e})",
                  file=sys.stderr)
            return 3
        repair(cache, cfg.lease_s, store)
        runner = CeleryRunner(cfg.broker, cfg.visibility_timeout, store)
    else:
        store = repair(cache, cfg.lease_s)
        runner = LocalRunner(cache.root, cfg.workers, cfg.lease_s, cfg.max_bytes, store)
    if cfg.max_bytes is not None:                 # a smaller limit than last time
        cache.evict(store, cfg.max_bytes, time.time() - cfg.lease_s)
    # uvicorn re-raises the SIGTERM it caught once it has shut down; exit through
    # `finally` then, so the workers give their jobs back instead of being orphaned.
    signal.signal(signal.SIGTERM, _exit)
    runner.start()
    threading.Thread(target=_janitor, args=(cache, store, cfg.lease_s), daemon=True).start()
    if cfg.broker:
        threading.Thread(target=_resender, args=(store, runner, cfg.lease_s, cfg.visibility_timeout),
                         daemon=True).start()
    try:
        app = create_app(cfg, store, cache, runner)
        # Everything loaded so far lives as long as the process: out of the collector's
        # sight, a full collection no longer walks ~6x10^4 objects (a pause of ~23 ms
        # that every request in flight waits out: the p99 of cache hits).
        gc.collect()
        gc.freeze()
        print(f"stbn serve: http://{cfg.host}:{cfg.port}  cache {cache.root}  "
              + (f"broker {_redacted(cfg.broker)}" if cfg.broker else
                 "no workers (--api-only)" if cfg.api_only else f"workers {cfg.workers}"),
              file=sys.stderr, flush=True)
        uvicorn.run(app, host=cfg.host, port=cfg.port, log_level="warning", access_log=False,
                    http=guarded_protocol(cfg.client_timeout, MAX_HEAD, max_connections()),
                    timeout_keep_alive=5)
    finally:
        runner.stop()
    return 0


def repair(cache, lease_s, store=None):
    """The store, with the cache folder made whole again after crashes and accidents:
    removals cut short, a lost or unreadable queue file (rebuilt from the entries on
    disk), and staging folders that no live job owns. With a store given (Redis), only
    the cache folder is repaired against it."""
    cache.empty_trash()                           # removals cut short by a crash
    if store is not None:
        cache.adopt_orphans(store)
        cache.sweep(store, time.time() - lease_s)
        return store
    path = cache.root / "queue.sqlite3"
    if not path.exists():                         # lost: its -wal and -shm belong to nothing now
        for suffix in ("-wal", "-shm", "-journal"):
            _unlink(f"{path}{suffix}")
    try:
        store = Store(path)
        store.check()
    except sqlite3.DatabaseError as e:
        aside = f"{path}.broken-{int(time.time())}"
        log.error("%s is unreadable (%s); moved to %s, rebuilding the queue from the entries",
                  path.name, e, os.path.basename(aside))
        for suffix in ("", "-wal", "-shm", "-journal"):
            if os.path.exists(f"{path}{suffix}"):
                os.replace(f"{path}{suffix}", f"{aside}{suffix}")
        store = Store(path)
    cache.adopt_orphans(store)
    cache.sweep(store, time.time() - lease_s)
    return store


def _unlink(name):
    try:
        os.unlink(name)
    except FileNotFoundError:
        pass


def _redacted(url):
    from urllib.parse import urlsplit
    u = urlsplit(url)
    return u._replace(netloc=f"{u.hostname}:{u.port}" if u.port else u.hostname).geturl()


def _janitor(cache, store, lease_s):
    """Every lease, clear staging folders whose worker died (see Cache.sweep)."""
    while True:
        time.sleep(lease_s)
        try:
            cache.sweep(store, time.time() - lease_s)
        except Exception:
            log.exception("sweeping the cache failed; trying again in %g s", lease_s)


def _resender(store, runner, lease_s, visibility_timeout):
    """With --broker: a task for every job that has lost its own. A running job whose
    lease ran out has lost its worker (killed, or its machine): its task is sent again
    at once, so that an idle worker takes the job within about a lease (Redis would
    deliver the dead worker's copy only after the visibility timeout; that late copy
    then finds the job done and ends). A job still queued a visibility timeout after
    it changed has lost its task (a replica killed between storing the job and sending
    it, or a task given up after its retries). Each replica sends one task per lapsed
    lease, or per quiet queued job, and again only a visibility timeout later (so no
    worker at all for hours piles up no copies); a needless one finds the job done or
    busy and ends."""
    sent = {}       # key -> (the row's mark when its task was last sent, when)
    while True:
        time.sleep(max(0.5, min(lease_s / 4, visibility_timeout / 4, 60.0)))
        try:
            now = time.time()
            lost = [(r["key"], r["updated"]) for r in store.list(0, 10_000, "queued")[1]
                    if r["updated"] < now - visibility_timeout]
            lost += [(r["key"], r["lease_until"]) for r in store.list(0, 10_000, "running")[1]
                     if (r["lease_until"] or 0) < now]
            for key, mark in lost:
                last = sent.get(key)
                if last is None or last[0] != mark or last[1] < now - visibility_timeout:
                    log.warning("job %s has no task any more; sending it again", key)
                    runner.submit(key)
                    sent[key] = (mark, now)
            sent = {k: v for k, v in sent.items() if v[1] >= now - visibility_timeout}
        except Exception:
            log.exception("looking for jobs without a task failed; trying again later")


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
