"""Issue 23, the service's second round: scene records under a full queue and a small
cache, members evicted under `stbn scene request`, HEAD on every GET route, the
client's keys, timeouts and retries, the server's start-up lines, and remote workers
that are cancelled or killed. Real `stbn serve`, redis-server and `stbn worker`."""
import json
import pathlib
import re
import subprocess
import sys
import time

import pytest
from conftest import request_and_build_agree, until

from stbn import scene
from stbn.spec import spec_key
from test_celery import REDIS, Redis, _running, farm  # noqa: F401 (farm: the fixture)
from test_service import SLOW, TINY, Service, _free_port, check_files, cli

AUTH = {"Authorization": "Bearer s3cret"}


def _manifest(seed, depth=2):
    return {"tile": [8, 8], "seed": seed, "pass": [{"name": "a", "sampling": "scalar", "depth": depth}]}


# -- 3: scene records -------------------------------------------------------------------

@pytest.mark.slow
def test_a_scene_refused_for_a_full_queue_leaves_no_record(tmp_path):
    s = Service(tmp_path / "cache", "--workers", "1", "--max-queue", "1")
    try:
        busy = s.http.post("/masks", json=SLOW).json()["key"]         # the one job there is room for
        for seed in range(6):
            r = s.http.post("/scenes", json=_manifest(100 + seed))
            assert r.status_code == 503 and r.json()["detail"].startswith("queue: full"), r.text
        assert s.http.get(f"/masks/{busy}").json()["status"] in ("queued", "running")   # still full
        assert s.http.get("/scenes").json()["total"] == 0
        assert list((s.cache / "scenes").iterdir()) == []            # no record, no temporary file
    finally:
        s.stop()


@pytest.mark.slow
def test_scene_records_count_in_the_cache_are_evicted_and_can_be_deleted(tmp_path):
    s = Service(tmp_path / "cache", "--workers", "1", "--lease-seconds", "2", "--cache-max-bytes", "1",
                env={"STBN_TOKENS": "s3cret"})
    try:
        first = s.http.post("/scenes", json=_manifest(1), headers=AUTH).json()
        s.wait(first["members"][0]["key"])
        record = s.cache / "scenes" / f"{first['key']}.json"
        mask = s.http.get("/masks").json()["items"][0]["bytes"]
        assert s.http.get("/healthz").json()["cache_bytes"] == mask + record.stat().st_size
        time.sleep(2.2)                      # both idle for a lease: the next scene evicts them
        second = s.http.post("/scenes", json=_manifest(2), headers=AUTH).json()
        assert [i["key"] for i in s.http.get("/scenes").json()["items"]] == [second["key"]]
        assert not record.exists() and s.http.get(f"/masks/{first['members'][0]['key']}").status_code == 404
        assert s.http.delete(f"/scenes/{second['key']}").status_code == 401
        assert s.http.delete(f"/scenes/{second['key']}", headers=AUTH).status_code == 204
        assert s.http.get(f"/scenes/{second['key']}").status_code == 404
        assert s.http.delete(f"/scenes/{second['key']}", headers=AUTH).status_code == 404
        assert s.http.delete("/scenes/..%2Fqueue.sqlite3", headers=AUTH).status_code == 404
        assert (s.cache / "queue.sqlite3").exists()
        assert s.http.get("/masks").json()["total"] >= 1              # its masks stay
    finally:
        s.stop()


@pytest.mark.slow
def test_hostile_scene_and_short_keys_are_404_and_touch_nothing(tmp_path):
    s = Service(tmp_path / "cache", "--workers", "1")
    try:
        posted = s.http.post("/scenes", json=_manifest(3)).json()
        mask = posted["members"][0]["key"]
        s.wait(mask)
        for key in ("..%2F..%2Fqueue.sqlite3", "%2E%2E", "0" * 64, posted["key"].upper(), posted["key"] + "0",
                    posted["key"][:16], "*", "%00", ".." + posted["key"][2:], mask):
            assert s.http.delete(f"/scenes/{key}").status_code in (404, 405), key
        for key in (mask[:16].upper(), mask[:15] + "%", mask[:16] + "%00", "*" * 16, ".." * 8, mask[:17]):
            r = s.http.get(f"/masks/{key}")
            assert r.status_code == 404 and r.json()["detail"].startswith("key: no mask"), (key, r.text)
        assert s.http.get(f"/masks/{mask[:16]}").json()["key"] == mask
        assert s.http.get(f"/scenes/{posted['key']}").status_code == 200
        assert sorted(p.name for p in (s.cache / "scenes").iterdir()) == [f"{posted['key']}.json"]
        assert (s.cache / "queue.sqlite3").exists() and (s.cache / "entries" / mask).is_dir()
    finally:
        s.stop()


# -- 4: a member evicted while `stbn scene request` waits ------------------------------

@pytest.mark.slow
def test_scene_request_makes_a_member_evicted_meanwhile_again(tmp_path):
    s = Service(tmp_path / "cache", "--workers", "1", "--lease-seconds", "1", "--cache-max-bytes", "1")
    try:
        manifest = {"tile": [8, 8], "pass": [
            {"name": "slow", "sampling": "scalar", "tile": [256, 256], "depth": 32},
            {"name": "old", "sampling": "scalar", "depth": 2}]}
        old = scene.plan(scene.parse(manifest))["members"][1]
        assert old["readers"] == ["old"]
        s.http.post("/masks", json=old["spec"])
        s.wait(old["key"])
        time.sleep(1.5)                      # idle: evicted when the slow member is done
        path = tmp_path / "scene.json"
        path.write_text(json.dumps(manifest))
        request_and_build_agree(cli, path, tmp_path / "out", s.url)
    finally:
        s.stop()


# -- 10: HEAD ---------------------------------------------------------------------------

@pytest.mark.slow
def test_every_get_route_answers_head(tmp_path):
    from stbn.service.api import ROUTERS, create_app
    from stbn.service.config import Config
    from stbn.service.gallery import ASSETS
    s = Service(tmp_path / "cache", "--workers", "1")
    try:
        posted = s.http.post("/scenes", json=_manifest(5)).json()
        mask = posted["members"][0]["key"]
        s.wait(mask)
        values = {"name": "mask.npy", "image": "thumb"}
        app = create_app(Config(cache_dir=tmp_path / "unused"), None, None, None)
        routes = [*app.routes, *(r for router in ROUTERS for r in router.routes)]   # as included
        paths = sorted({r.path for r in routes if "GET" in (getattr(r, "methods", None) or ())})
        assert len(paths) >= 13, paths
        for path in paths:
            here = {**values, "key": posted["key"] if "/scenes/" in path else mask,
                    **({"name": sorted(ASSETS)[0]} if path.startswith("/static/") else {}),
                    **({"name": "scene.json"} if path.startswith("/scenes/") else {})}
            url = re.sub(r"{(\w+)}", lambda m: here[m[1]], path)
            got, head = s.http.get(url), s.http.head(url)
            assert got.status_code == 200, (url, got.text)
            assert head.status_code == 200 and head.content == b"", (url, head.status_code)
            assert head.headers["content-type"] == got.headers["content-type"], url
            if "content-length" in got.headers:
                assert head.headers["content-length"] == got.headers["content-length"], url
        assert "head" not in json.dumps(s.http.get("/openapi.json").json()["paths"]).lower()
    finally:
        s.stop()


# -- 12: the size of a scene ------------------------------------------------------------

@pytest.mark.slow
def test_a_scene_of_too_many_masks_is_422_before_it_is_planned(tmp_path):
    from stbn.service.scenes_api import MAX_MEMBERS
    s = Service(tmp_path / "cache", "--workers", "1")
    try:
        passes = [{"name": f"p{n}", "sampling": "scalar", "depth": 1, "spp": 16} for n in range(64)]
        r = s.http.post("/scenes", json={"tile": [1, 1], "pass": passes})
        assert r.status_code == 422 and r.json()["detail"] == (
            f"pass: at most {MAX_MEMBERS} masks a scene on this server (the sum of each pass's spp, "
            "1 for spp_axis = w), got 1024"), r.text
        assert s.http.get("/masks").json()["total"] == 0 and s.http.get("/scenes").json()["total"] == 0
        fits = {"tile": [1, 1], "pass": passes[:MAX_MEMBERS // 16]}
        assert s.http.post("/scenes", json=fits).status_code in (200, 202)
        four = {"tile": [4, 4], "pass": [{**p, "spp_axis": "w"} for p in passes]}   # 64 masks
        assert s.http.post("/scenes", json=four).status_code in (200, 202)
    finally:
        s.stop()


# -- 11 and 13: the client's keys, timeouts, retries and URLs ---------------------------

@pytest.mark.slow
def test_status_and_fetch_take_the_short_key_and_status_is_a_summary(tmp_path):
    s = Service(tmp_path / "cache", "--workers", "1")
    try:
        spec = {**TINY, "seed": 31}
        key = spec_key(spec)
        s.wait(s.http.post("/masks", json=spec).json()["key"])
        made = cli("generate", "scalar", "--size", "16x16x4", "--seed", "31", "--format", "npy",
                   "-o", tmp_path / "local", "--report")
        assert made.returncode == 0 and f"key {key[:16]}" in made.stdout, made.stdout
        st = cli("status", key[:16], "--server", s.url)
        assert st.returncode == 0, st.stderr
        lines = st.stdout.splitlines()
        assert lines[0] == key and len(lines) <= 8, st.stdout
        text = st.stdout
        assert "ready" in text and "scalar 16x16x4" in text and "ago" in text and "mask.npy" in text
        full = cli("status", key[:16], "--server", s.url, "--json")
        assert full.returncode == 0 and json.loads(full.stdout)["key"] == key
        assert json.loads(full.stdout) == s.http.get(f"/masks/{key}").json()
        got = cli("fetch", key[:16], "--server", s.url, "-o", tmp_path / "fetched")
        assert got.returncode == 0 and got.stdout.strip() == key, got.stderr
        assert (tmp_path / "fetched" / "mask.npy").read_bytes() == (tmp_path / "local" / "mask.npy").read_bytes()
        for bad in ("0" * 16, key[:15], key[:16].upper() + "x", "g" * 16):
            r = cli("status", bad, "--server", s.url)
            assert r.returncode == 2 and r.stderr.count("\n") == 1, (bad, r.stderr)
        assert s.http.delete(f"/masks/{key[:16]}").status_code == 404   # only reads take a short key
    finally:
        s.stop()


@pytest.mark.slow
def test_request_timeout_prints_the_key_for_fetch(tmp_path):
    s = Service(tmp_path / "cache", "--workers", "1")
    try:
        r = cli("request", "scalar", "--size", "256x256x32", "--format", "npy", "--server", s.url,
                "-o", tmp_path / "o", "--timeout", "0.5", "-q")
        key = spec_key(SLOW)
        assert r.returncode == 1 and r.stdout.strip() == key, (r.stdout, r.stderr)
        assert f"stbn fetch {key}" in r.stderr and r.stderr.count("\n") == 1, r.stderr
        fetched = cli("fetch", r.stdout.strip(), "--server", s.url, "-o", tmp_path / "o", "-q")
        assert fetched.returncode == 0, fetched.stderr
        check_files(s, s.http.get(f"/masks/{key}").json())
    finally:
        s.stop()


@pytest.mark.slow
def test_fetch_of_a_file_found_corrupt_waits_and_gets_the_mask_made_again(tmp_path):
    s = Service(tmp_path / "cache", "--workers", "1")
    try:
        key = s.http.post("/masks", json={**TINY, "seed": 32}).json()["key"]
        s.wait(key)
        assert s.http.get(f"/masks/{key}").status_code == 200        # an answer the service keeps
        path = s.cache / "entries" / key / "mask.npy"
        good = path.read_bytes()
        with open(path, "r+b") as f:                                  # flip one byte, same size
            f.seek(len(good) - 1)
            f.write(bytes([good[-1] ^ 0xFF]))
        r = cli("fetch", key, "--server", s.url, "-o", tmp_path / "o", "-q", "--timeout", "60")
        assert r.returncode == 0, r.stderr
        assert (tmp_path / "o" / "mask.npy").read_bytes() == good
        assert s.generations(key) == 2
    finally:
        s.stop()


@pytest.mark.slow
def test_fetch_of_a_mask_evicted_between_two_of_its_files_asks_for_it_again(tmp_path):
    """`stbn fetch` (run here, to act between its requests) of a mask that another mask
    evicts from a tiny cache after its first file: the spec is posted again, the mask
    made again and fetched whole; no part of the first try is left."""
    import argparse
    import hashlib
    from stbn.client import remote
    s = Service(tmp_path / "cache", "--workers", "1", "--lease-seconds", "1", "--cache-max-bytes", "1")
    try:
        spec = {**TINY, "seed": 160}
        key = s.http.post("/masks", json=spec).json()["key"]
        first, second = (f["name"] for f in s.wait(key)["files"])       # mask.npy, mask.json
        listed = {f["name"]: f["sha256"] for f in s.http.get(f"/masks/{key}").json()["files"]}
        evicted = []

        def evict_before_the_second_file(request):
            if request.url.path.endswith(f"/files/{second}") and not evicted:
                time.sleep(1.3)             # idle for a lease: the next mask made evicts it
                other = s.http.post("/masks", json={**TINY, "seed": 161}).json()["key"]
                s.wait(other)
                assert s.http.get(f"/masks/{key}").status_code == 404
                evicted.append(other)
        out = tmp_path / "out" / "o"
        args = argparse.Namespace(server=s.url, token=None, output=str(out), timeout=60.0, quiet=True, key=key)
        with remote._client(args) as client:
            client.event_hooks["request"].append(evict_before_the_second_file)
            assert remote._cmd_fetch(client, args) == 0
        assert evicted and s.generations(key) == 2
        assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["o"]     # no staging left
        assert sorted(p.name for p in out.iterdir()) == sorted([first, second])
        assert hashlib.sha256((out / first).read_bytes()).hexdigest() == listed[first]   # the same bytes
        assert json.loads((out / second).read_bytes())["key"] == key
    finally:
        s.stop()


@pytest.mark.slow
def test_a_port_out_of_range_is_a_malformed_url(tmp_path):
    for url in ("http://127.0.0.1:99999", "http://127.0.0.1:0", "https://h:65536/"):
        for args in (["status", "ab" * 32], ["fetch", "ab" * 32, "-o", str(tmp_path / "o")],
                     ["request", "scalar", "-o", str(tmp_path / "o")]):
            r = cli(*args, "--server", url)
            assert (r.returncode, r.stderr) == (2, f"stbn: error: server: the port must be in [1, 65535], "
                                                   f"got {url!r}\n"), (url, args, r.stderr)
    assert not (tmp_path / "o").exists()


# -- 11: the server's start-up lines ----------------------------------------------------

def test_broker_without_the_celery_extra_is_one_line_naming_the_extra(tmp_path):
    hidden = tmp_path / "hidden"                # as if the extra were not installed
    for name in ("redis", "celery", "kombu"):
        (hidden / name).mkdir(parents=True)
        (hidden / name / "__init__.py").write_text(
            f"raise ModuleNotFoundError(\"No module named '{name}'\", name={name!r})\n")
    env = {"PYTHONPATH": str(hidden)}
    for args in (["serve", "--port", str(_free_port()), "--cache", str(tmp_path / "c")],
                 ["worker", "--cache", str(tmp_path / "c")]):
        r = cli(*args, "--broker", "redis://127.0.0.1:1/0", env=env)
        assert (r.returncode, r.stderr) == (2, "stbn: error: --broker needs Celery and redis: "
                                               "pip install 'stbn[celery]'\n"), r.stderr


@pytest.mark.slow
def test_an_unreachable_broker_names_its_url_and_exits_3(tmp_path):
    url = f"redis://:hidden@127.0.0.1:{_free_port()}/0"
    r = subprocess.run([str(pathlib.Path(sys.executable).with_name("stbn")), "serve", "--port",
                        str(_free_port()), "--cache", str(tmp_path / "c"), "--broker", url],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 3, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(f"stbn: error: --broker: cannot reach {url.replace(':hidden@', '')} ("), r.stderr
    assert "hidden" not in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_workers_0_is_refused_unless_api_only_and_hostile_combinations_are_one_line(tmp_path):
    port = str(_free_port())
    for flags, line in (
            (["--workers", "0"], "--workers: 0 runs no jobs; pass --api-only if another `stbn serve` on "
                                 "the same --cache runs them"),
            (["--api-only", "--workers", "2"], "--api-only: runs no workers here, so --workers must be 0 or "
                                               "left out, got 2"),
            (["--api-only", "--broker", "redis://127.0.0.1:1/0"],
             "--api-only: with --broker no workers run here anyway (`stbn worker` runs the jobs)"),
            (["--workers", "-1", "--api-only"], "--workers: must be >= 0, got -1")):
        r = cli("serve", "--port", port, "--cache", str(tmp_path / "c"), *flags)
        assert (r.returncode, r.stderr) == (2, f"stbn: error: {line}\n"), (flags, r.stderr)
    r = cli("serve", "--api-only=yes", "--cache", str(tmp_path / "c"))
    assert r.returncode == 2 and "--api-only" in r.stderr.splitlines()[-1]
    assert "another `stbn serve` on the same --cache runs the jobs" in " ".join(cli("serve", "--help").stdout.split())


@pytest.mark.slow
def test_an_api_only_replica_refuses_new_jobs_until_a_worker_runs_on_its_cache(tmp_path):
    lease = ("--lease-seconds", "2")
    api = Service(tmp_path / "cache", "--api-only", *lease)
    worker = None
    try:
        spec = {**TINY, "seed": 150}
        for path, body in (("/masks", spec), ("/scenes", _manifest(150))):
            r = api.http.post(path, json=body)
            assert r.status_code == 503 and int(r.headers["retry-after"]) > 0, r.text
            assert r.json()["detail"] == ("workers: no worker has been seen: start "
                                          "`stbn serve --workers N` on this cache")
        assert api.http.get("/masks").json()["total"] == 0 and api.http.get("/scenes").json()["total"] == 0
        assert api.http.get("/healthz").json()["worker_seen_s"] is None

        worker = Service(tmp_path / "cache", "--workers", "1", *lease)
        assert 0 <= api.http.get("/healthz").json()["worker_seen_s"] < 2
        r = api.http.post("/masks", json=spec)
        assert r.status_code == 202, r.text
        check_files(api, api.wait(spec_key(spec)))
        assert api.http.post("/masks", json=spec).status_code == 200
        assert api.http.post("/scenes", json=_manifest(150)).status_code in (200, 202)

        worker.stop()
        worker = None
        time.sleep(2.5)                     # a lease without a word from any worker
        r = api.http.post("/masks", json={**TINY, "seed": 151})
        detail = r.json()["detail"]
        assert r.status_code == 503 and re.fullmatch(r"workers: no worker has been seen for [2-9] s: "
                                                     r"start `stbn serve --workers N` on this cache", detail)
        assert api.http.post("/masks", json=spec).status_code == 200     # ready masks are still served
        assert api.http.get(f"/masks/{spec_key({**TINY, 'seed': 151})}").status_code == 404
    finally:
        api.stop()
        if worker is not None:
            worker.stop()


@pytest.mark.slow
def test_with_a_broker_new_jobs_are_refused_until_a_stbn_worker_is_up(farm):
    a = farm.api()
    spec = {**TINY, "seed": 152}
    r = a.http.post("/masks", json=spec)
    assert r.status_code == 503 and int(r.headers["retry-after"]) > 0, r.text
    assert r.json()["detail"] == "workers: no worker has been seen: start `stbn worker` with this service's --broker"
    assert a.http.get(f"/masks/{spec_key(spec)}").status_code == 404
    farm.worker()
    assert a.http.post("/masks", json=spec).status_code == 202
    check_files(a, a.wait(spec_key(spec), timeout=60))
    assert a.http.post("/masks", json=spec).status_code == 200


# -- 8 and 14: remote workers -----------------------------------------------------------

@pytest.mark.slow
def test_cancelling_a_job_on_a_remote_worker_ends_its_task(farm):
    a = farm.api()
    worker = farm.worker("--server", a.url)
    key = a.http.post("/masks", json=SLOW).json()["key"]
    _running(a, key)
    assert a.http.delete(f"/masks/{key}").json()["status"] == "cancelled"
    until(lambda: "succeeded" in worker.output(), 90, "the task to end")   # a loaded CI runner is slow
    time.sleep(1)
    out = worker.output()
    assert "NoneType" not in out and "sending it again" not in out and "retry" not in out.lower(), out
    assert a.http.get(f"/masks/{key}").json()["status"] == "cancelled"


@pytest.mark.slow
def test_a_remote_worker_killed_mid_job_costs_about_one_lease(farm, tmp_path):
    lease = 3.0
    flags = ["--lease-seconds", str(lease), "--visibility-timeout", "3600"]    # the defaults' ratio
    a = farm.api(*flags)
    workers = [farm.worker("--server", a.url, *flags) for _ in range(2)]
    key = a.http.post("/masks", json=SLOW).json()["key"]
    _running(a, key)
    owner = farm.redis.store.get(key)["owner"]
    next(w for w in workers if w.proc.pid == int(owner.split(":")[1])).kill9()
    killed = time.monotonic()
    until(lambda: farm.redis.store.get(key)["owner"] not in (None, owner), 4 * lease, "another owner")
    assert time.monotonic() - killed <= 2 * lease       # was: the visibility timeout, an hour
    body = a.wait(key, timeout=120)
    local = cli("generate", "scalar", "--size", "256x256x32", "--format", "npy", "-o", tmp_path / "local", "-q")
    assert local.returncode == 0, local.stderr
    assert a.http.get(f"/masks/{key}/files/mask.npy").content == (tmp_path / "local" / "mask.npy").read_bytes()
    check_files(a, body)
    assert farm.redis.store.generations(key) == 2
