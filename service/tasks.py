"""Jobs as Celery tasks over Redis (`stbn serve --broker URL`, `stbn worker`).

The API sends one task per queued key (CeleryRunner.submit); the job's state, lease,
progress and single flight stay in the Redis store (redis_store.RedisStore), so the
task itself is only "make KEY". Delivery guarantees come from Celery:

- acks_late: a task is acknowledged when it returns, so a worker killed mid-job
  (kill -9, a lost machine) leaves its message unacknowledged, and Redis hands it out
  again once the visibility timeout has passed; the lease in the store has run out
  by then, so the next worker claims the job (at most store.MAX_ATTEMPTS times);
- a delivery that finds the job under another worker's live lease (a duplicate, or
  the visibility timeout was shorter than the job) is retried after a lease, at most
  MAX_RETRIES times, and is dropped once the job is ready, failed or cancelled;
- a worker stopping (SIGTERM) gives its job back and sends the task again.

One `stbn worker` runs one job at a time (Celery's solo pool: the OpenCL engine uses
every core of its machine anyway); run one per machine, or `--scale worker=N`.
"""
import logging
import threading
import time

QUEUE = "stbn"
TASK = "stbn.make_mask"
MAX_RETRIES = 20          # re-deliveries of a task whose job someone else holds, or that met a fault
log = logging.getLogger("stbn.service.tasks")


def celery_app(broker, visibility_timeout):
    from celery import Celery
    app = Celery("stbn", broker=broker, set_as_current=False)
    app.conf.update(
        task_acks_late=True,                  # acknowledged only once the job is done
        task_reject_on_worker_lost=True,
        task_ignore_result=True,              # the store holds the outcome
        task_default_queue=QUEUE,
        worker_prefetch_multiplier=1,         # a busy worker holds no other task
        worker_hijack_root_logger=False,
        broker_connection_retry_on_startup=True,
        broker_transport_options={
            "visibility_timeout": visibility_timeout,
            # look for messages of dead workers every quarter timeout, not every 100 s
            "unacked_restore_interval": max(1, int(visibility_timeout / 4)),
            "unacked_restore_throttle": 1,
        },
    )
    app.task(name=TASK, bind=True, max_retries=MAX_RETRIES, acks_late=True)(_make_mask)
    return app


class WorkerState:
    """What the task of one `stbn worker` process runs with (set before it consumes)."""
    store = cache = upload = None
    lease_s, max_bytes, owner = 15.0, None, None
    stopping = threading.Event()


def _make_mask(task, key):
    from stbn.service.worker import run_job, transient
    w = WorkerState
    try:
        outcome, spec = w.store.claim_key(key, w.owner, w.lease_s)
    except Exception as e:
        if transient(e):
            raise task.retry(countdown=_backoff(task)) from e
        raise
    if outcome == "busy":           # another worker holds a live lease: look again after it
        raise task.retry(countdown=w.lease_s)
    if outcome != "claimed":        # ready, failed, cancelled or gone: nothing to do
        return outcome
    log.info("job %s: started", key)
    try:
        run_job(w.store, w.cache, key, spec, w.owner, w.lease_s, w.stopping, None, w.max_bytes, w.upload)
    except Exception as e:          # run_job gave the job back: the fault is not the job's
        log.warning("job %s: %s; sending it again", key, e)
        raise task.retry(countdown=_backoff(task)) from e
    if w.stopping.is_set() and (w.store.get(key) or {}).get("status") == "queued":
        task.apply_async((key,))    # given back on the way out: the next worker takes it
    return "done"


def _backoff(task):
    return min(60.0, 2.0 ** task.request.retries)


class CeleryRunner:
    """The runner of `stbn serve --broker`: sends tasks; the workers run elsewhere."""

    def __init__(self, broker, visibility_timeout, store):
        self.app, self.store = celery_app(broker, visibility_timeout), store

    def start(self):
        pass

    def submit(self, key):
        self.app.send_task(TASK, args=(key,), queue=QUEUE, retry=True,
                           retry_policy={"max_retries": 3, "interval_start": 0.2, "interval_step": 0.5})

    def alive(self):
        return self.store.workers_alive()

    def stop(self, grace_s=5.0):
        pass


def uploader(server, token=None):
    """upload(key, owner, folder) for run_job: PUT the entry's files as one tar to the
    service (uploads_api); False if the job is no longer ours there."""
    import hashlib
    import json
    import tarfile
    import tempfile
    import httpx
    from stbn.kinds import estimated_seconds
    from stbn.service.worker import Unavailable
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    http = httpx.Client(base_url=server.rstrip("/"), headers=headers, timeout=120.0)

    def upload(key, owner, folder):
        record = (folder / "mask.json").read_bytes()
        record_sha256 = hashlib.sha256(record).hexdigest()
        # A service with --verify-uploads may make the mask again before it answers.
        answer_s = 120.0 + 2 * estimated_seconds(json.loads(record)["spec"])
        with tempfile.TemporaryFile() as tar_file:
            with tarfile.open(fileobj=tar_file, mode="w:") as tar:
                for path in sorted(folder.iterdir()):
                    tar.add(path, arcname=path.name, recursive=False)
            tar_file.seek(0)
            r = http.put(f"/masks/{key}/upload", params={"owner": owner}, content=tar_file,
                         headers={"X-Record-SHA256": record_sha256, "Content-Type": "application/x-tar"},
                         timeout=httpx.Timeout(120.0, read=answer_s))
        if r.status_code == 409:
            return False
        if r.status_code in (502, 503, 504):
            raise Unavailable(f"server: {r.status_code} {r.text}")   # sent again later
        if r.status_code != 200:
            raise RuntimeError(f"upload refused: {r.status_code} {r.text}")
        return True
    return upload


def run_worker(broker, visibility_timeout, lease_s, cache=None, upload=None, max_bytes=None):
    """`stbn worker`: consume tasks until stopped (SIGTERM or Ctrl-C give the job back)."""
    from celery import signals
    from stbn.service.redis_store import RedisStore
    import stbn.generate  # noqa: F401 -- load the engine before the first job
    w = WorkerState
    w.store, w.cache, w.upload, w.lease_s, w.max_bytes = RedisStore(broker), cache, upload, lease_s, max_bytes
    from stbn.service.worker import instance_name
    w.owner = instance_name()
    if upload is not None:
        from stbn.service.worker import clean_orphans
        clean_orphans()                       # job folders of --server workers killed here
    signals.worker_shutting_down.connect(lambda **kw: w.stopping.set(), weak=False)
    threading.Thread(target=_announce, args=(w,), daemon=True).start()
    app = celery_app(broker, visibility_timeout)
    app.worker_main(["worker", "--pool", "solo", "--queues", QUEUE, "--loglevel", "INFO",
                     "--hostname", f"stbn-{w.owner.replace(':', '-')}",
                     "--without-gossip", "--without-mingle", "--without-heartbeat"])


def _announce(w):
    # /healthz counts the workers that said so within redis_store.WORKER_TTL_S.
    while True:
        try:
            w.store.worker_seen(w.owner)
        except Exception as e:
            log.warning("could not announce this worker: %s", e)
        time.sleep(2.0)
