"""Job execution: worker processes that claim jobs from the store and fill the cache.

A runner is what the API talks to; it has four methods:

    start()       begin executing queued jobs
    submit(key)   a job for key was just queued in the store (a hint to start it now)
    stop()        stop executing; jobs in progress go back to the queue
    alive()       how many executors are up (shown by /healthz)

LocalRunner is the embedded default: worker processes on this machine that poll the
SQLite store. While they are up it also records so in the store (Store.worker_seen),
for replicas that run none (`stbn serve --api-only`). The distributed runner
(stbn.service.tasks.CeleryRunner) sends a Celery task in submit() whose worker
(`stbn worker`) calls run_job() with the Redis store, so the API stays the same.
"""
import logging
import multiprocessing
import os
import pathlib
import signal
import socket
import sqlite3
import tempfile
import threading
import time
import uuid

from stbn.service.cache import Cache, RECORD, remove_path
from stbn.service.store import Store, storage_full

POLL_S = 0.5           # an idle worker looks for work this often (submit() wakes it sooner)
MAX_PAUSE_S = 60.0     # longest back-off of a worker that cannot write, or of a respawn
QUICK_DEATH_S = 30.0   # a worker that dies younger than this is restarted with a back-off
log = logging.getLogger("stbn.service.worker")


class Interrupted(Exception):
    """Raised from the progress callback: the job was cancelled, taken over, or we stop."""


class Job:
    """One claimed job: progress callback for generate() and the lease heartbeat."""

    def __init__(self, store, key, owner, lease_s, stopping):
        self.store, self.key, self.owner, self.lease_s = store, key, owner, lease_s
        self.stopping, self.lost, self.over = stopping, threading.Event(), threading.Event()
        self.progress, self.base, self.span = 0.0, 0.0, 0.0
        self.phase, self.done, self.total = None, 0, 0

    def __call__(self, phase, done, total):
        if self.lost.is_set() or self.stopping.is_set():
            raise Interrupted()
        if phase != self.phase:
            # The engine's phases are not known here (kinds differ), so each new phase
            # spans half of what is left: progress only goes up and ends below 1
            # until the entry is ready.
            self.phase, self.base, self.span = phase, self.progress, (1.0 - self.progress) / 2
        frac = min(done / total, 1.0) if total > 0 else 0.0
        self.progress = max(self.progress, self.base + self.span * frac)
        self.done, self.total = done, total

    def heartbeat(self, parent_pid):
        while not self.over.wait(max(0.2, self.lease_s / 5)):
            if parent_pid is not None and os.getppid() != parent_pid:
                os._exit(1)      # the service died: stop now; the lease will run out
            try:
                renewed = self.store.heartbeat(self.key, self.owner, self.lease_s, self.progress,
                                               self.phase, self.done, self.total)
            except Exception as e:   # the store is away for a moment (full disk, Redis restart)
                log.warning("job %s: could not renew the lease: %s", self.key, e)
                continue
            if not renewed:
                self.lost.set()


def run_job(store, cache, key, spec, owner, lease_s, stopping, parent_pid, max_bytes=None, upload=None):
    """Make the entry for a claimed job and mark it ready (or failed).

    parent_pid: exit if this process's parent is no longer it (None: never). upload:
    a worker without the cache folder (cache is None) makes the mask in a folder of
    its own and calls upload(key, owner, folder); the service publishes it and marks
    it ready, or answers that the job is no longer ours (then it returns False)."""
    from stbn.generate import generate
    from stbn.spec import normalize
    job = Job(store, key, owner, lease_s, stopping)
    beat = threading.Thread(target=job.heartbeat, args=(parent_pid,), daemon=True)
    beat.start()
    try:
        # Once per job, in the process that reads the files: an env map's image must still
        # be the one its key names (generate() refuses a spec whose key differs).
        spec = normalize(spec)
        if upload is not None:
            with tempfile.TemporaryDirectory(prefix=job_prefix()) as tmp:
                gen = store.log_generation(key, owner)
                try:
                    generate(spec, key, pathlib.Path(tmp) / key, progress=job)
                except BaseException as e:
                    store.end_generation(gen, type(e).__name__)
                    raise
                store.end_generation(gen, "ready")
                upload(key, owner, pathlib.Path(tmp) / key)
            return
        sealed = cache.sealed(key, spec)     # published by a worker killed before it said so
        if sealed is None:
            cache.discard(key, staging=True)   # what a killed worker left
            gen = store.log_generation(key, owner)
            try:
                generate(spec, key, cache.entry(key), progress=job)
            except BaseException as e:
                store.end_generation(gen, type(e).__name__)
                raise
            store.end_generation(gen, "ready")
            sealed = cache.sealed(key, spec)
            if sealed is None:
                raise RuntimeError(f"{RECORD} or a file is missing after generation")
        if store.finish(key, owner, *sealed):
            if max_bytes is not None:
                cache.evict(store, max_bytes, time.time() - lease_s)
        else:
            _drop_if_cancelled(store, cache, key)
    except Interrupted:
        if job.lost.is_set():
            _drop_if_cancelled(store, cache, key)
        else:
            store.release(key, owner)  # stopping: the next worker adopts or redoes it
    except Exception as e:
        if storage_full(e) or transient(e):   # not the job's fault: give it back, the worker waits
            try:
                store.release(key, owner)
            except Exception:
                pass                 # then its lease runs out instead
            raise
        log.error("job %s failed", key, exc_info=e)     # the traceback; the row gets one line
        store.fail(key, owner, " ".join(f"{type(e).__name__}: {e}".split()))
    finally:
        job.over.set()
        beat.join()


def instance_name():
    """host:pid:random: names a worker (a job's owner) or a service in the store, unique
    even where a pid is reused or a container's host name repeats."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def job_prefix(pid=None):
    """The start of the name of a --server worker's job folder in TMPDIR: it names its
    process, so that a later worker can tell the folders of dead ones."""
    return f"stbn-job-{os.getpid() if pid is None else pid}.{socket.gethostname()}."


def clean_orphans():
    """Remove the job folders in TMPDIR of workers of this machine that are gone (killed
    mid-job: nothing else removes them). Those of live processes stay."""
    import re
    pattern = re.compile(r"stbn-job-(\d+)\.")
    for path in pathlib.Path(tempfile.gettempdir()).glob("stbn-job-*"):
        m = pattern.match(path.name)
        if not m or not path.name.startswith(job_prefix(m.group(1))) or _alive(int(m.group(1))):
            continue
        log.info("removing %s, left by a worker that is gone", path)
        remove_path(path)


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:      # another user's: alive
        pass
    return True


class Unavailable(Exception):
    """A peer (the service a worker uploads to) is away for now: try later."""


def transient(e):
    """Whether an error is the network's or a peer's (the service, Redis): try later."""
    import httpx
    return isinstance(e, (Unavailable, httpx.TransportError)) or \
        type(e).__module__.startswith("redis.") and ("Connection" in type(e).__name__
                                                     or "Timeout" in type(e).__name__)


def _drop_if_cancelled(store, cache, key):
    # Cancelled while we published: leave nothing behind. (Lost to another owner
    # after our lease ran out: the entry is theirs now, leave it.) A worker without
    # the cache folder (--server) published nothing: its folder went with the job.
    if cache is not None and (store.get(key) or {}).get("status") == "cancelled":
        cache.discard(key)


def _worker_main(cache_dir, lease_s, max_bytes, parent_pid, wake):
    """wake: this worker's end of a socket pair; any byte on it means "look now"."""
    logging.basicConfig(level=logging.INFO, format="stbn worker: %(levelname)s %(name)s: %(message)s")
    stopping = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stopping.set())
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # Ctrl-C is the parent's to handle
    cache = Cache(cache_dir)
    store = Store(cache.root / "queue.sqlite3")
    owner = instance_name()
    import stbn.generate  # noqa: F401 -- load the engine before the first job
    log.info("worker %d: ready", os.getpid())
    wake.settimeout(POLL_S)
    pause = 0.0                      # back-off while the disk is full (or SQLite fails)
    while not stopping.is_set() and os.getppid() == parent_pid:
        try:
            claimed = store.claim(owner, lease_s)
            if claimed is not None:
                run_job(store, cache, *claimed, owner, lease_s, stopping, parent_pid, max_bytes)
            pause = 0.0
        except (OSError, sqlite3.Error) as e:
            if not (storage_full(e) or isinstance(e, sqlite3.OperationalError)):
                raise
            pause = min(MAX_PAUSE_S, max(1.0, pause * 2))
            log.warning("worker %s: %s; trying again in %g s", os.getpid(), e, pause)
            stopping.wait(pause)
            continue
        if claimed is None:
            try:
                if not wake.recv(4096):
                    return           # the parent closed its end: it is gone
            except (TimeoutError, InterruptedError):
                pass


class LocalRunner:
    """Worker processes on this machine; dead ones are replaced.

    Each worker has its own socket pair for wake-ups. The API thread only ever does a
    non-blocking send on it, so no worker, however it died, can make submit() wait
    (a shared multiprocessing.Event can: its set() waits for every sleeper to wake,
    and one killed while asleep never does).
    """

    def __init__(self, cache_dir, workers, lease_s, max_bytes=None, store=None):
        self.args = (str(pathlib.Path(cache_dir).resolve()), lease_s, max_bytes, os.getpid())
        self.count, self.lease_s, self.store = workers, lease_s, store
        self.name = instance_name()
        self.ctx = multiprocessing.get_context("spawn")   # no OpenCL or threads inherited
        self.workers, self.stopping = [], threading.Event()   # [(process, our socket end)]
        self.watcher = threading.Thread(target=self._watch, daemon=True)
        self.announcer = None

    def _spawn(self):
        ours, theirs = socket.socketpair()
        ours.setblocking(False)
        p = self.ctx.Process(target=_worker_main, args=self.args + (theirs,), daemon=True)
        p.start()
        theirs.close()              # the child has its own copy now
        return p, ours

    def _watch(self):
        # A worker that dies within QUICK_DEATH_S of its start (it crashes at once, e.g.
        # it cannot open its files) is restarted later each time: 1, 2, 4 .. 60 s.
        born = {i: time.monotonic() for i in range(len(self.workers))}
        quick, due = {}, {}          # slot -> quick deaths in a row; slot -> restart time
        while not self.stopping.wait(1.0):
            now = time.monotonic()
            for i, (p, ours) in enumerate(self.workers):
                if p.is_alive():
                    continue
                if i not in due:
                    quick[i] = quick.get(i, 0) + 1 if now - born[i] < QUICK_DEATH_S else 0
                    due[i] = now + (min(MAX_PAUSE_S, 2.0 ** (quick[i] - 1)) if quick[i] else 0.0)
                if now >= due[i]:
                    del due[i]
                    ours.close()
                    p.join()
                    self.workers[i] = self._spawn()
                    born[i] = time.monotonic()

    def _say_up(self, failing):
        """Tell the shared store that jobs queued on this cache will run, while a worker
        process is up: a replica without workers (--api-only) queues new jobs only while
        some `stbn serve` with workers says so (deps.Context). Whether it failed."""
        try:
            if self.alive():
                self.store.worker_seen(self.name)
            return False
        except Exception as e:       # full disk, a locked file: said again next time
            if not failing:
                log.warning("could not record that this service's workers are up: %s", e)
            return True

    def _announce(self, failing):
        while not self.stopping.wait(max(0.2, self.lease_s / 5)):
            failing = self._say_up(failing)

    def start(self):
        self.workers = [self._spawn() for _ in range(self.count)]
        self.watcher.start()
        if self.store is not None and self.count:
            # Once before the API answers (a replica may ask at once), then every lease / 5.
            self.announcer = threading.Thread(target=self._announce, args=(self._say_up(False),), daemon=True)
            self.announcer.start()

    def submit(self, key):
        for _, ours in list(self.workers):
            try:
                ours.send(b"!")
            except OSError:         # full: it has a wake-up pending; dead: the watcher replaces it
                pass

    def alive(self):
        return sum(p.is_alive() for p, _ in self.workers)

    def stop(self, grace_s=5.0):
        self.stopping.set()
        if self.watcher.is_alive():
            self.watcher.join()
        if self.announcer is not None:
            self.announcer.join()
        workers, self.workers = self.workers, []
        for p, _ in workers:
            p.terminate()            # SIGTERM: give the job back at its next progress call
        deadline = time.time() + grace_s
        for p, ours in workers:
            p.join(max(0.0, deadline - time.time()))
            if p.is_alive():
                p.kill()
                p.join()
            ours.close()
