"""The service under hostile use (issue 13): killed workers, bypass attempts, foreign
origins, slow clients, lost data and bad flags, each against a real `stbn serve` on
127.0.0.1 started by the test (helpers from test_service)."""
import os
import pathlib
import signal
import time

from stbn.spec import spec_key
from test_service import TINY, Service


def _worker_pids(svc):
    """The service's worker processes (spawned children; not its resource tracker)."""
    pids = []
    for children in pathlib.Path(f"/proc/{svc.proc.pid}/task").glob("*/children"):
        for pid in children.read_text().split():
            try:
                if b"spawn_main" in pathlib.Path(f"/proc/{pid}/cmdline").read_bytes():
                    pids.append(int(pid))
            except FileNotFoundError:
                pass
    return pids


def _until(predicate, timeout=60, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_a_worker_killed_while_idle_does_not_wedge_the_api(tmp_path):
    s = Service(tmp_path / "cache", "--workers", "1")
    try:
        [pid] = _until(lambda: _worker_pids(s), what="a worker")
        time.sleep(1.5)                    # idle: asleep, waiting for a wake-up
        os.kill(pid, signal.SIGKILL)       # as the OOM killer would
        _until(lambda: [p for p in _worker_pids(s) if p != pid], what="the replacement worker")
        spec = {**TINY, "seed": 31}
        r = s.http.post("/masks", json=spec, timeout=10)
        assert r.status_code in (200, 202), r.text
        assert s.http.get("/healthz", timeout=5).json()["workers"] == 1
        s.wait(spec_key(spec))
    finally:
        s.stop()
