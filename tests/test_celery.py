"""`stbn serve --broker` and `stbn worker` (issue 9): API replicas sharing job state in a
real redis-server, real Celery worker processes, and the faults of a studio farm:
killed workers, a Redis restart, a killed replica. Masks are tiny; every wait is bounded."""
import concurrent.futures
import hashlib
import io
import os
import pathlib
import re
import shutil
import subprocess
import tarfile
import time

import pytest
from conftest import run_cli
from conftest import Child
from test_service import SLOW, STBN, TINY, Service, _free_port, check_files

from stbn.spec import spec_key

REDIS = shutil.which("redis-server")
pytestmark = pytest.mark.skipif(REDIS is None, reason="redis-server is not installed (apt-get install redis-server)")
LEASE = ["--lease-seconds", "2", "--visibility-timeout", "4"]


class Redis:
    """redis-server on a free loopback port, AOF on (fsync always), in its own folder."""

    def __init__(self, folder):
        self.folder = pathlib.Path(folder)
        self.folder.mkdir(exist_ok=True)
        self.port = _free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.start()

    def start(self):
        self.proc = subprocess.Popen(
            [REDIS, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(self.folder),
             "--appendonly", "yes", "--appendfsync", "always", "--save", "", "--protected-mode", "yes"],
            stdout=open(self.folder / "redis.log", "a"), stderr=subprocess.STDOUT)
        from stbn.service.redis_store import RedisStore
        self.store = RedisStore(self.url)
        deadline = time.monotonic() + 20
        while True:
            try:
                self.store.check()
                return
            except Exception:
                assert self.proc.poll() is None and time.monotonic() < deadline, (self.folder / "redis.log").read_text()
                time.sleep(0.05)

    def kill9(self):
        self.proc.kill()
        self.proc.wait(10)

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)


class Worker(Child):
    """One `stbn worker` process (its own process group, so kill9 takes it whole)."""

    def __init__(self, redis, *flags, env=None):
        self.log = open(redis.folder.parent / f"worker-{_free_port()}.log", "w+")
        self.proc = subprocess.Popen(STBN + ["worker", "--broker", redis.url, *LEASE, *flags],
                                     env={**os.environ, **(env or {})}, stdout=self.log,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + 60
        while " ready." not in self.output():
            assert self.proc.poll() is None, self.output()
            assert time.monotonic() < deadline, f"stbn worker did not come up: {self.output()}"
            time.sleep(0.1)



@pytest.fixture
def farm(tmp_path):
    """Start and stop redis, replicas and workers: farm.api(), farm.worker(...)."""
    class Farm:
        redis = Redis(tmp_path / "redis")
        cache = tmp_path / "cache"
        started = []

        def api(self, *flags, env=None):
            s = Service(self.cache, "--broker", self.redis.url, *LEASE, *flags, env=env)
            self.started.append(s)
            return s

        def worker(self, *flags, env=None):
            w = Worker(self.redis, *(flags or ("--cache", str(self.cache))), env=env)
            self.started.append(w)
            return w
    f = Farm()
    yield f
    for p in reversed(f.started):
        p.stop()
    f.redis.stop()


def _running(svc, key, timeout=60):
    deadline = time.monotonic() + timeout
    while True:
        body = svc.http.get(f"/masks/{key}").json()
        if body["status"] == "running" and body["progress"] > 0:
            return body
        assert body["status"] in ("queued", "running") and time.monotonic() < deadline, body
        time.sleep(0.05)


@pytest.mark.slow
def test_fifty_posts_over_two_replicas_make_one_generation(farm):
    a, b = farm.api(), farm.api()
    farm.worker()
    spec = {**TINY, "seed": 7}
    with concurrent.futures.ThreadPoolExecutor(16) as pool:
        answers = list(pool.map(lambda i: (a, b)[i % 2].http.post("/masks", json=spec), range(50)))
    assert {r.status_code for r in answers} <= {200, 202}
    assert {r.json()["key"] for r in answers} == {spec_key(spec)}
    body = b.wait(spec_key(spec), timeout=60)
    check_files(a, body)
    check_files(b, body)
    time.sleep(1.0)         # duplicate deliveries, had there been any, would have run by now
    assert farm.redis.store.generations(spec_key(spec)) == 1
    for svc in (a, b):
        health = svc.http.get("/healthz").json()
        assert health["workers"] == 1 and health["jobs"]["ready"] == 1


@pytest.mark.slow
def test_a_worker_killed_mid_job_is_delivered_again_with_the_same_bytes(farm, tmp_path):
    a = farm.api()
    first = farm.worker()
    key = a.http.post("/masks", json=SLOW).json()["key"]
    _running(a, key)
    first.kill9()                            # no ack: the message is handed out again
    task_id = re.search(r"Task stbn\.make_mask\[([0-9a-f-]+)\] received", first.output()).group(1)
    assert a.http.get(f"/masks/{key}/files/mask.npy").status_code == 404
    second = farm.worker()
    body = a.wait(key, timeout=120)
    deadline = time.monotonic() + 15         # the same message, not a new one, came again
    while f"[{task_id}] received" not in second.output():
        assert time.monotonic() < deadline, second.output()
        time.sleep(0.2)
    check_files(a, body)
    assert farm.redis.store.generations(key) == 2
    assert a.http.get(f"/masks/{key}").json()["error"] is None
    local = run_cli("generate", "scalar", "--size", "x".join(map(str, SLOW["size"])), "--format", "npy",
                    "-o", tmp_path / "local", "-q", timeout=120)
    assert local.returncode == 0, local.stderr
    assert a.http.get(f"/masks/{key}/files/mask.npy").content == (tmp_path / "local" / "mask.npy").read_bytes()
    assert not list((farm.cache / "entries").glob(f".{key}.*"))      # the killed one's staging is gone


@pytest.mark.slow
def test_a_worker_stopped_with_sigterm_gives_its_job_back(farm):
    a = farm.api()
    first = farm.worker()
    key = a.http.post("/masks", json=SLOW).json()["key"]
    _running(a, key)
    first.proc.terminate()
    first.proc.wait(30)                      # it stops at its next progress call
    assert a.http.get(f"/masks/{key}").json()["status"] == "queued"
    assert "sending it again" not in first.output() and "Traceback" not in first.output()
    farm.worker()                            # takes the task the first one sent again
    check_files(a, a.wait(key, timeout=120))
    assert farm.redis.store.generations(key) == 2
    assert farm.redis.store.get(key)["attempts"] == 1     # a job given back is not a death


@pytest.mark.slow
def test_a_redis_restart_loses_no_accepted_job(farm):
    a = farm.api()
    farm.worker()
    keys = [a.http.post("/masks", json=SLOW).json()["key"]]
    _running(a, keys[0])                     # one job running, two waiting in Redis
    keys += [a.http.post("/masks", json={**TINY, "seed": 20 + n}).json()["key"] for n in range(2)]
    farm.redis.kill9()                       # with appendfsync always, every 202 is on disk
    down = a.http.post("/masks", json={**TINY, "seed": 99})
    assert down.status_code == 503 and down.json()["detail"].startswith("state:")
    assert a.http.get("/healthz").status_code == 503
    time.sleep(1)
    farm.redis.start()                       # the worker and the replica reconnect
    for key in keys:
        check_files(a, a.wait(key, timeout=90))
    assert a.http.get("/healthz").json()["jobs"]["ready"] == 3


@pytest.mark.slow
def test_a_job_whose_task_was_lost_is_sent_again(farm):
    a = farm.api("--visibility-timeout", "8")    # longer than a worker takes to start, plus 2 s
    spec = {**TINY, "seed": 60}
    # As if a replica died between storing the job and sending its task.
    from stbn.spec import normalize
    farm.redis.store.submit(spec_key(spec), normalize(spec), 10)
    farm.worker()
    time.sleep(2)
    assert a.http.get(f"/masks/{spec_key(spec)}").json()["status"] == "queued"   # no task yet
    check_files(a, a.wait(spec_key(spec), timeout=30))       # sent again after a visibility timeout


@pytest.mark.slow
def test_one_replica_killed_the_other_keeps_serving(farm):
    a, b = farm.api(), farm.api()
    farm.worker()
    key = a.http.post("/masks", json={**TINY, "seed": 30}).json()["key"]
    a.kill9()
    check_files(b, b.wait(key, timeout=60))
    other = b.http.post("/masks", json={**TINY, "seed": 31})
    assert other.status_code in (200, 202)
    check_files(b, b.wait(other.json()["key"], timeout=60))


@pytest.mark.slow
def test_a_scene_posted_to_one_replica_is_seen_by_the_other(farm):
    a, b = farm.api(), farm.api()
    farm.worker()
    manifest = {"tile": [8, 8], "pass": [{"name": "grain", "sampling": "scalar", "depth": 2}]}
    posted = a.http.post("/scenes", json=manifest).json()
    assert b.http.post("/scenes", json=manifest).json()["key"] == posted["key"]
    assert len(list((farm.cache / "scenes").glob("*.json"))) == 1
    b.wait(posted["members"][0]["key"], timeout=60)
    seen = b.http.get(f"/scenes/{posted['key']}").json()
    assert seen["status"] == "ready" and seen["plan"] == posted["plan"]
    assert [i["key"] for i in a.http.get("/scenes").json()["items"]] == [posted["key"]]
    assert f"/gallery/scenes/{posted['key']}" in b.http.get("/").text


@pytest.mark.slow
def test_a_remote_worker_uploads_and_every_replica_sees_progress_cancel_and_evict(farm):
    env = {"STBN_TOKENS": "farm-token"}
    auth = {"Authorization": "Bearer farm-token"}
    a, b = farm.api(env=env), farm.api(env=env)
    farm.worker("--server", a.url, "--token", "farm-token")
    # Progress of a worker with no cache folder, seen by both replicas.
    key = b.http.post("/masks", json=SLOW, headers=auth).json()["key"]
    assert _running(a, key)["phase"] and _running(b, key)["phase"]
    cancelled = a.http.delete(f"/masks/{key}", headers=auth)       # cancel from the other one
    assert cancelled.status_code == 200 and cancelled.json()["status"] == "cancelled"
    time.sleep(3)                            # the worker sees it at its next heartbeat
    assert b.http.get(f"/masks/{key}").json()["status"] == "cancelled"
    assert not (farm.cache / "entries" / key).exists()
    # A finished mask arrives by upload; evicted from one replica, gone from both.
    small = b.http.post("/masks", json={**TINY, "seed": 40}, headers=auth).json()["key"]
    check_files(b, b.wait(small, timeout=120))   # after the cancelled job has ended: slow under load
    check_files(a, a.wait(small))
    assert b.http.delete(f"/masks/{small}", headers=auth).status_code == 204
    assert a.http.get(f"/masks/{small}").status_code == 404
    assert not (farm.cache / "entries" / small).exists()


@pytest.mark.slow
def test_an_answer_kept_by_one_replica_is_not_served_after_an_evict_on_the_other(farm):
    a, b = farm.api(), farm.api()
    farm.worker()
    spec = {**TINY, "seed": 42}
    key = a.http.post("/masks", json=spec).json()["key"]
    a.wait(key, timeout=60)
    kept = [b.http.post("/masks", json=spec) for _ in range(3)]      # b keeps the answer
    assert {r.status_code for r in kept} == {200} and kept[0].content == kept[2].content
    assert a.http.delete(f"/masks/{key}").status_code == 204
    again = b.http.post("/masks", json=spec)
    assert again.status_code == 202 and again.json()["files"] == []  # a new job, not the evicted record
    body = b.wait(key, timeout=60)
    assert body["created"] > kept[0].json()["created"]
    check_files(b, b.http.get(f"/masks/{key}").json())               # b keeps this one now
    assert a.http.delete(f"/masks/{key}").status_code == 204
    assert b.http.get(f"/masks/{key}").status_code == 404


def _tar(files):
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:") as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


@pytest.mark.slow
def test_an_upload_is_checked_file_by_file_and_published_whole(farm, tmp_path):
    env = {"STBN_TOKENS": "farm-token"}
    auth = {"Authorization": "Bearer farm-token"}
    a = farm.api("--max-voxels", "1024", env=env)     # uploads up to 1024 * 64 B + 1 MiB
    spec = {**TINY, "seed": 50}
    farm.redis.store.worker_seen("tester")                             # we play the worker
    key = a.http.post("/masks", json=spec, headers=auth).json()["key"]
    outcome, normal = farm.redis.store.claim_key(key, "tester", 60)
    assert outcome == "claimed"
    made = run_cli("generate", "scalar", "--size", "16x16x4", "--seed", "50", "--format", "npy",
                   "-o", tmp_path / "made", "-q", timeout=120)
    assert made.returncode == 0, made.stderr
    files = {p.name: p.read_bytes() for p in (tmp_path / "made").iterdir()}
    record = hashlib.sha256(files["mask.json"]).hexdigest()

    def put(body, owner="tester", sha=record, headers=auth):
        return a.http.put(f"/masks/{key}/upload", params={"owner": owner}, content=body,
                          headers={**headers, "X-Record-SHA256": sha})
    assert put(_tar(files), headers={}).status_code == 401
    assert put(_tar(files), owner="someone-else").status_code == 409
    assert put(_tar(files), sha="0" * 64).json()["detail"].startswith("mask.json: does not match")
    flipped = {**files, "mask.npy": files["mask.npy"][:-1] + bytes([files["mask.npy"][-1] ^ 1])}
    assert put(_tar(flipped)).json()["detail"] == "mask.npy: does not match its sha256 in mask.json"
    assert put(_tar({**files, "extra.bin": b"x"})).status_code == 422
    assert put(_tar({**files, "../escape": b"x"})).status_code == 422
    assert put(b"not a tar at all").status_code == 422
    assert put(b"\0" * (3 << 20)).status_code == 413
    assert a.http.get(f"/masks/{key}").json()["status"] == "running"
    assert not (farm.cache / "entries" / key).exists()              # nothing was published
    assert not list((farm.cache / "entries").glob(".*"))            # nor left behind
    good = put(_tar(files))
    assert good.status_code == 200, good.text
    body = a.http.get(f"/masks/{key}").json()
    assert body["status"] == "ready" and body["spec"] == normal
    check_files(a, body)
    assert put(_tar(files)).status_code == 409                      # done: no second publish


@pytest.mark.slow
def test_broker_flags_are_checked(tmp_path):
    for flags, field in ((["--broker", "http://x"], "--broker"), (["--broker", "redis://h:99999/0"], "--broker"),
                         (["--broker", "redis://h:1/0", "--visibility-timeout", "1"], "--visibility-timeout")):
        r = run_cli("serve", "--cache", tmp_path / "c", *flags, timeout=60)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and field in r.stderr, r.stderr
    r = run_cli("worker", "--broker", "redis://h:1/0", "--server", "ftp://x", timeout=60)
    assert r.returncode == 2 and "--server" in r.stderr, r.stderr
    r = run_cli("worker", "--broker", "redis://h:1/0", timeout=60)
    assert r.returncode == 2 and "--server" in r.stderr, r.stderr


def _same_steps(store):
    """One scripted history of jobs, its answers and rows without clocks."""
    from stbn.service.store import QueueFull
    out = []

    def row(key):
        r = store.get(key)
        return r and {k: v for k, v in r.items() if k not in ("created", "updated", "last_used", "lease_until")}
    for n in (1, 2):
        out.append(row(store.submit(f"k{n}", {"n": n}, 5)["key"]))
        time.sleep(0.01)
    out.append(row(store.submit("k1", {"n": 1}, 5)["key"]))          # single flight
    out.append(store.claim("o1", 30))                                  # the oldest: k1
    out += [store.heartbeat("k1", "o1", 30, 0.4, "swap", 4, 10), store.heartbeat("k1", "o2", 30, 0.9, "x", 1, 1)]
    out += [store.heartbeat("k1", "o1", 30, 0.2, "swap", 5, 10), row("k1"), sorted(store.live_keys())]
    out += [store.finish("k1", "o1", 100, "a" * 64), store.finish("k1", "o1", 100, "a" * 64), store.counts()]
    store.requeue("k1", "regenerating: gone")
    out += [row("k1"), store.counts(), store.cancel("k2"), store.cancel("nope"), store.counts()]
    out.append(row(store.submit("k2", {"n": 2}, 5)["key"]))           # a cancelled job is queued again
    try:
        store.submit("k3", {"n": 3}, 2)
        out.append("no QueueFull")
    except QueueFull:
        out.append("QueueFull")
    out.append(store.claim("o3", 30))
    store.release("k1", "o3")
    out.append(row("k1"))
    out.append(store.claim("o4", 30))
    store.fail("k1", "o4", "ValueError: bad")
    out += [row("k1"), store.adopt("k4", {"n": 4}, 50, "b" * 64), store.adopt("k4", {"n": 4}, 50, "b" * 64)]
    out += [store.counts(), [(c["key"], c["bytes"]) for c in store.eviction_candidates(time.time() + 1)]]
    out.append(store.drop_idle("k4", 0.0))
    out += [store.drop_idle("k4", time.time() + 1), store.counts()]
    for n in range(3):                       # a job that keeps losing its worker fails
        out.append(store.claim(f"dies{n}", -1))
    out += [store.claim("last", 30), row("k2")]
    total, rows = store.list(0, 10)
    out += [total, [r["key"] for r in rows], store.list(0, 10, "failed")[0], store.forget("k2", "queued")]
    out += [store.forget("k2", "failed"), row("k2"), store.counts()]
    return out


def test_the_redis_store_answers_as_the_sqlite_store(tmp_path):
    from stbn.service.store import Store
    redis = Redis(tmp_path / "redis")
    try:
        assert _same_steps(redis.store) == _same_steps(Store(tmp_path / "queue.sqlite3"))
    finally:
        redis.stop()
