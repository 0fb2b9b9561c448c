"""The mask service end to end: a real `stbn serve` on 127.0.0.1, driven over HTTP and
through the CLI. Masks are tiny so that generation takes a fraction of a second."""
import concurrent.futures
import hashlib
import json
import pathlib
import sqlite3
import subprocess
import sys
import threading
import time

import pytest
from conftest import STBN, Service, _free_port, run_cli, write_exr  # noqa: F401 (STBN, _free_port: imported from here by other service tests)

from stbn.spec import SpecError, normalize, spec_key

TINY = {"kind": "scalar", "size": [16, 16, 4], "format": "npy"}
# A job long enough to be caught running: a few heartbeats (lease / 5) at the least. The
# engine keeps getting faster: 128x128x32 took seconds once, 0.6 s now on two cores.
SLOW = {**TINY, "size": [256, 256, 32]}


def cli(*args, env=None):
    return run_cli(*args, env=env, timeout=120)


def check_files(svc, body):
    """Download every listed file; each must match its sha256 and size."""
    for f in body["files"]:
        r = svc.http.get(f["url"])
        assert r.status_code == 200
        assert hashlib.sha256(r.content).hexdigest() == f["sha256"] and len(r.content) == f["bytes"]


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    s = Service(tmp_path_factory.mktemp("svc") / "cache", "--workers", "2", "--lease-seconds", "2")
    yield s
    s.stop()


@pytest.mark.slow
def test_post_poll_and_file_semantics(svc):
    spec = {**TINY, "seed": 1, "format": "png16"}
    key = spec_key(spec)
    r = svc.http.post("/masks", json=spec)
    assert r.status_code == 202 and r.headers["location"] == f"/masks/{key}"
    assert float(r.headers["retry-after"]) > 0
    seen = []
    body = svc.wait(key, seen=seen)
    progress = [p for _, p in seen]
    assert progress == sorted(progress) and progress[-1] == 1.0 and 0 <= progress[0]
    assert body["quality"]["histogram_deviation"] >= 0 and body["timings"]["engine_wall"] > 0
    assert [f["name"] for f in body["files"]] == [f"mask_{z:04d}.png" for z in range(4)] + ["mask.json"]

    # Another spelling of the same spec is the same key, and ready now.
    again = svc.http.post("/masks", json={"format": "png16", "seed": 1.0, "size": "16x16x4", "sigma": 1.90})
    assert again.status_code == 200 and again.json()["key"] == key
    check_files(svc, body)

    f = body["files"][0]
    r = svc.http.get(f["url"])
    data = r.content
    assert r.headers["etag"] == f'"{f["sha256"]}"' and "immutable" in r.headers["cache-control"]
    assert svc.http.get(f["url"], headers={"If-None-Match": r.headers["etag"]}).status_code == 304
    part = svc.http.get(f["url"], headers={"Range": "bytes=2-5"})
    assert part.status_code == 206 and part.content == data[2:6]
    assert part.headers["content-range"] == f"bytes 2-5/{len(data)}"
    assert svc.http.get(f["url"], headers={"Range": "bytes=-3"}).content == data[-3:]
    assert svc.http.get(f["url"], headers={"Range": f"bytes={len(data)}-"}).status_code == 416

    record = json.loads(svc.http.get(f"/masks/{key}/files/mask.json").content)
    assert record["key"] == key and record["files"] == [{k: v for k, v in g.items() if k != "url"}
                                                        for g in body["files"][:-1]]
    for name in ("..%2Fqueue.sqlite3", "..%2F..%2Fqueue.sqlite3", "%2e%2e", "mask.npy", "%2F"):
        assert svc.http.get(f"/masks/{key}/files/{name}").status_code == 404, name
    assert svc.http.get("/masks/..%2F..%2Fqueue.sqlite3").status_code == 404
    assert svc.http.get(f"/masks/{'0' * 64}").status_code == 404

    page = svc.http.get("/masks", params={"limit": 1, "status": "ready"}).json()
    assert page["total"] >= 1 and len(page["items"]) == 1 and page["items"][0]["status"] == "ready"
    health = svc.http.get("/healthz").json()
    assert health["ok"] and health["workers"] == 2 and health["jobs"]["ready"] >= 1


@pytest.mark.parametrize("raw", [
    {"sigma": 99}, {"size": [16, 16, 4], "colour": 1}, {"format": "gif"}, {"size": "axb"},
    {"kind": "fractal"}, {"seed": -1}, {"layout": "stack", "format": "png8"}])
def test_bad_spec_is_422_with_the_cli_line(svc, raw):
    with pytest.raises(SpecError) as err:
        normalize(raw)
    r = svc.http.post("/masks", json=raw)
    assert r.status_code == 422 and r.json() == {"detail": str(err.value)}


@pytest.mark.slow
def test_limits_and_bad_bodies(svc):
    r = svc.http.post("/masks", json={"size": [4096, 4096, 1]})
    assert r.status_code == 413 and r.json()["detail"].startswith("size: W*H*D must be at most")
    # The spec allows sigma_i up to 8.4; this server (--max-sigma 8 by default) less.
    r = svc.http.post("/masks", json={"kind": "unitvec", "sigma_i": 8.2})
    assert r.json()["detail"].startswith("sigma_i: must be at most 8")
    assert svc.http.post("/masks", json={"seed": 1, "pad": "x" * 20000}).status_code == 413
    r = svc.http.post("/masks", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["detail"].startswith("body: ")
    assert svc.http.post("/masks", json=[1, 2]).json()["detail"] == "spec: must be a JSON object"
    assert svc.http.get("/masks", params={"limit": 0}).status_code == 422
    # The CLI shows the same lines and exits 2: checked locally, or by the server's limits.
    bad = cli("request", "scalar", "--sigma", "99", "--server", svc.url, "-o", "unused")
    # the API's text, its field named as the flag typed
    assert bad.returncode == 2 and bad.stderr.strip() == f"stbn: error: --{svc.http.post('/masks', json={'sigma': 99}).json()['detail']}"
    big = cli("request", "scalar", "--size", "4096x4096x1", "--server", svc.url, "-o", "unused")
    assert big.returncode == 2 and "size: W*H*D must be at most" in big.stderr


def test_4d_and_stratified_specs_through_the_service(svc):
    """Issue 11's fields go through the spec: a 4-D mask, a stratified one, and the
    impossible combinations as 422 with the CLI's line."""
    four = {"size": "8x6x3x2", "axes": "2x2", "sigma_w": 2.5, "format": "png16"}
    key = spec_key(four)
    assert svc.http.post("/masks", json=four).status_code in (200, 202)
    body = svc.wait(key)
    assert len(body["files"]) == 3 * 2 + 1
    check_files(svc, body)
    record = json.loads(svc.http.get(f"/masks/{key}/files/mask.json").content)
    assert record["spec"]["size"] == [8, 6, 3, 2] and record["spec"]["axes"] == "2x2"
    assert "(z, w) = (k % D, k // D)" in record["frame_order"] and "lf_zw" in record["quality"]
    strat = {"size": [8, 8, 4], "time": "stratified", "format": "npy"}
    assert svc.http.post("/masks", json=strat).status_code in (200, 202)
    assert svc.wait(spec_key(strat))["files"][0]["name"] == "mask.npy"
    for raw in ({"size": [8, 8, 4], "axes": "2x2"}, {"size": [8, 8, 4, 2], "time": "stratified"},
                {"size": [8, 8, 4], "sigma_w": 1.9}, {"kind": "vector", "size": [8, 8, 4, 2]}):
        with pytest.raises(SpecError) as err:
            normalize(raw)
        r = svc.http.post("/masks", json=raw)
        assert r.status_code == 422 and r.json() == {"detail": str(err.value)}


def test_fifty_identical_posts_make_one_generation(svc):
    # 25 at once before the job starts and 25 at once while it runs (two workers idle).
    spec = {**TINY, "size": [64, 64, 16], "seed": 50}
    key = spec_key(spec)

    def wave(n):
        start = threading.Barrier(n)

        def post(_):
            start.wait()
            return svc.http.post("/masks", json=spec)
        with concurrent.futures.ThreadPoolExecutor(n) as pool:
            return list(pool.map(post, range(n)))

    answers = wave(25)
    deadline = time.monotonic() + 60
    while svc.http.get(f"/masks/{key}").json()["status"] == "queued":
        assert time.monotonic() < deadline
        time.sleep(0.02)
    answers += wave(25)
    assert {r.status_code for r in answers} <= {200, 202}
    assert {r.json()["key"] for r in answers} == {key}
    svc.wait(key)
    assert svc.generations(key) == 1


@pytest.mark.slow
def test_cli_request_status_fetch_cancel(svc, tmp_path):
    out = tmp_path / "a"
    r = cli("request", "scalar", "--size", "16x16x4", "--seed", "2", "--format", "npy",
            "--server", svc.url, "-o", str(out))
    assert r.returncode == 0, r.stderr
    key = r.stdout.strip()
    assert key == spec_key({**TINY, "seed": 2})
    body = svc.http.get(f"/masks/{key}").json()
    for f in body["files"]:
        assert hashlib.sha256((out / f["name"]).read_bytes()).hexdigest() == f["sha256"]
    assert sorted(p.name for p in out.iterdir()) == sorted(f["name"] for f in body["files"])

    st = cli("status", key, "--server", svc.url, "--json")
    assert st.returncode == 0 and json.loads(st.stdout)["status"] == "ready"
    fetched = cli("fetch", key, "--server", svc.url, "-o", str(tmp_path / "b"))
    assert fetched.returncode == 0, fetched.stderr
    assert (tmp_path / "b" / "mask.npy").read_bytes() == (out / "mask.npy").read_bytes()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]    # no staging left

    gone = cli("cancel", key, "--server", svc.url)
    assert gone.returncode == 0 and "evicted" in gone.stdout
    assert not (svc.cache / "entries" / key).exists()
    assert cli("status", key, "--server", svc.url).returncode == 2
    assert cli("status", key, "--server", f"http://127.0.0.1:{_free_port()}").returncode == 3


def test_cancel_stops_a_running_job(svc):
    spec = {**TINY, "size": [128, 128, 16], "seed": 3}
    key = spec_key(spec)
    svc.http.post("/masks", json=spec)
    deadline = time.monotonic() + 60
    while svc.http.get(f"/masks/{key}").json()["status"] == "queued":
        assert time.monotonic() < deadline
        time.sleep(0.02)
    r = svc.http.delete(f"/masks/{key}")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    with sqlite3.connect(svc.cache / "queue.sqlite3") as db:
        while db.execute("SELECT outcome FROM generations WHERE key = ?", (key,)).fetchone()[0] is None:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    assert svc.http.get(f"/masks/{key}").json()["status"] == "cancelled"
    assert not list((svc.cache / "entries").glob(f"*{key}*"))     # no entry, no staging


def test_corrupt_file_is_never_served(svc):
    spec = {**TINY, "seed": 7}
    key = spec_key(spec)
    svc.http.post("/masks", json=spec)
    body = svc.wait(key)
    good = svc.http.get(f"/masks/{key}/files/mask.npy").content
    path = svc.cache / "entries" / key / "mask.npy"
    with open(path, "r+b") as f:           # flip one byte, same size
        f.seek(len(good) - 1)
        f.write(bytes([good[-1] ^ 0xFF]))
    r = svc.http.get(f"/masks/{key}/files/mask.npy")
    assert r.status_code == 503 and "sha256" in r.json()["detail"] and "retry-after" in r.headers
    body = svc.wait(key)                     # made again
    check_files(svc, body)
    assert svc.http.get(f"/masks/{key}/files/mask.npy").content == good
    assert svc.generations(key) == 2


@pytest.mark.slow
def test_queue_full_cancel_and_tokens(tmp_path):
    (tmp_path / "tokens").write_text("# service tokens\ns3cret\n")
    s = Service(tmp_path / "cache", "--max-queue", "2", "--token-file",
                str(tmp_path / "tokens"), env={"STBN_TOKENS": "other"})
    try:
        s.hold_workers()                     # jobs stay queued
        a, b, c = ({**TINY, "seed": n} for n in (11, 12, 13))
        r = s.http.post("/masks", json=a)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert s.http.post("/masks", json=a, headers={"Authorization": "Bearer nope"}).status_code == 403
        auth = {"Authorization": "Bearer s3cret"}
        assert s.http.post("/masks", json=a, headers=auth).status_code == 202
        assert s.http.post("/masks", json=b, headers={"Authorization": "Bearer other"}).status_code == 202
        assert s.http.post("/masks", json=a, headers=auth).status_code == 202    # joins, not a new job
        full = s.http.post("/masks", json=c, headers=auth)
        assert full.status_code == 503 and int(full.headers["retry-after"]) > 0
        assert s.http.get(f"/masks/{spec_key(a)}").json()["status"] == "queued"   # reads need no token

        assert s.http.delete(f"/masks/{spec_key(a)}").status_code == 401
        r = s.http.delete(f"/masks/{spec_key(a)}", headers=auth)
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        assert cli("cancel", spec_key(b), "--server", s.url).returncode == 2      # no token
        assert cli("cancel", spec_key(b), "--server", s.url, env={"STBN_TOKEN": "s3cret"}).returncode == 0
        assert cli("status", spec_key(b), "--server", s.url).returncode == 1      # cancelled
        assert s.http.post("/masks", json=c, headers=auth).status_code == 202    # room again
        listed = s.http.get("/masks", params={"status": "cancelled"}).json()
        assert sorted(i["key"] for i in listed["items"]) == sorted([spec_key(a), spec_key(b)])
        assert s.http.post("/masks", json=a, headers=auth).json()["status"] == "queued"  # asked again
    finally:
        s.stop()
    refused = cli("serve", "--host", "0.0.0.0", "--port", str(_free_port()), "--cache", str(tmp_path / "c2"),
                  env={"STBN_TOKENS": ""})
    assert refused.returncode == 2 and "--insecure" in refused.stderr


@pytest.mark.slow
def test_kill_during_job_then_restart_completes(tmp_path):
    spec = SLOW
    key = spec_key(spec)
    first = Service(tmp_path / "cache", "--workers", "1", "--lease-seconds", "2")
    try:
        first.http.post("/masks", json=spec)
        deadline = time.monotonic() + 60
        while first.http.get(f"/masks/{key}").json()["phase"] is None:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert first.http.get(f"/masks/{key}/files/mask.npy").status_code == 404
        first.kill9()
    finally:
        first.stop()
    assert not (first.cache / "entries" / key).exists()      # nothing partial was published
    second = Service(tmp_path / "cache", "--workers", "1", "--lease-seconds", "2")
    try:
        body = second.wait(key, timeout=150)
        check_files(second, body)
        assert not list((second.cache / "entries").glob(f".{key}.*"))   # staging cleared
        assert second.generations(key) == 2
    finally:
        second.stop()


@pytest.mark.slow
def test_two_services_on_one_cache_generate_each_key_once(tmp_path):
    a = Service(tmp_path / "cache", "--workers", "1")
    b = Service(tmp_path / "cache", "--workers", "1")
    try:
        keyed = [{**TINY, "seed": 100 + n} for n in range(4)]
        jobs = [(svc, spec) for spec in keyed for svc in (a, b) * 5]
        with concurrent.futures.ThreadPoolExecutor(16) as pool:
            codes = list(pool.map(lambda job: job[0].http.post("/masks", json=job[1]).status_code, jobs))
        assert set(codes) <= {200, 202}
        for spec in keyed:
            key = spec_key(spec)
            assert a.wait(key)["files"] == b.wait(key)["files"]
            assert a.generations(key) == 1
    finally:
        a.stop()
        b.stop()


@pytest.mark.slow
def test_lru_eviction_keeps_recently_used(tmp_path):
    s = Service(tmp_path / "cache", "--workers", "1", "--lease-seconds", "3", "--cache-max-bytes", "12000")
    try:
        first, second, third = ({**TINY, "seed": n} for n in (21, 22, 23))
        for spec in (first, second):
            s.http.post("/masks", json=spec)
            s.wait(spec_key(spec))
        time.sleep(3.2)                                   # both idle for longer than a lease
        assert s.http.get(f"/masks/{spec_key(first)}/files/mask.npy").status_code == 200
        s.http.post("/masks", json=third)
        s.wait(spec_key(third))
        assert s.http.get(f"/masks/{spec_key(second)}").status_code == 404   # least recently used
        assert not (s.cache / "entries" / spec_key(second)).exists()
        check_files(s, s.http.get(f"/masks/{spec_key(first)}").json())
        assert s.http.get("/healthz").json()["cache_bytes"] <= 12000
    finally:
        s.stop()


@pytest.mark.slow
def test_openapi_property_run_finds_no_server_error(tmp_path):
    s = Service(tmp_path / "cache", "--workers", "1", "--max-voxels", "1024", "--max-sigma", "3",
                "--max-queue", "100000")
    try:
        s.http.post("/masks", json=TINY)         # a real key, so keyed routes get past 404
        s.wait(spec_key(TINY))
        config = tmp_path / "schemathesis.toml"
        config.write_text(f'[parameters]\nkey = "{spec_key(TINY)}"\nname = "mask.npy"\n')
        schemathesis = pathlib.Path(sys.executable).with_name("schemathesis")
        r = subprocess.run([str(schemathesis), "--config-file", str(config), "run",
                            f"{s.url}/openapi.json", "--checks",
                            "not_a_server_error", "--max-examples", "40", "--phases",
                            "examples,coverage,fuzzing,stateful", "--seed", "1",
                            # within the subprocess bound below on a loaded 2-core machine
                            "--max-time", "110", "--request-timeout", "20"],
                           capture_output=True, text=True, timeout=170, cwd=tmp_path)
        assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
        assert s.http.get("/healthz").status_code == 200
    finally:
        s.stop()


@pytest.mark.slow
def test_envmap_images_only_from_the_image_dir(svc, tmp_path):
    env = {"kind": "envmap", "size": [8, 8, 2], "iterations": 10, "format": "npy"}
    r = svc.http.post("/masks", json={**env, "image": "/etc/passwd"})
    assert r.status_code == 422 and r.json()["detail"].startswith("image: this server reads no images")
    images = tmp_path / "images"
    images.mkdir()
    write_exr(images / "sky.exr", 1.0)
    write_exr(tmp_path / "outside.exr", 1.0)
    s = Service(tmp_path / "cache", "--workers", "1", "--image-dir", str(images))
    try:
        for name in ("../outside.exr", str(tmp_path / "outside.exr"), "missing.exr"):
            r = s.http.post("/masks", json={**env, "image": name})
            assert r.status_code == 422 and r.json()["detail"].startswith("image: "), r.text
        first = s.http.post("/masks", json={**env, "image": "sky.exr"})
        assert first.status_code in (200, 202), first.text
        body = s.wait(first.json()["key"])
        assert body["spec"]["image_sha256"]
        write_exr(images / "sky.exr", 2.0)          # new content: a new mask, not the cached one
        second = s.http.post("/masks", json={**env, "image": "sky.exr"})
        assert second.status_code in (200, 202) and second.json()["key"] != first.json()["key"]
    finally:
        s.stop()


def test_size_has_one_rule_for_the_cli_and_the_api_and_the_schema_says_it(svc):
    """[W, H] (the CLI's WxH), [W, H, D], [W, H, D, T] and the text form, all one key per
    mask; the schema says so, and time_budget is a number there."""
    schema = svc.http.get("/openapi.json").json()["paths"]["/masks"]["post"]
    props = schema["requestBody"]["content"]["application/json"]["schema"]["properties"]
    array, text = props["size"]["oneOf"]
    assert (array["minItems"], array["maxItems"], text["type"]) == (2, 4, "string")
    assert props["time_budget"] == {"type": "number"} and props["iterations"] == {"type": "integer"}
    keys = set()
    for size in ([6, 5], [6, 5, 1], "6x5", "6x5x1", [6, 5, 1, 1], "6X5x1x1"):
        r = svc.http.post("/masks", json={"size": size, "format": "npy"})
        assert r.status_code in (200, 202), (size, r.text)
        keys.add(r.json()["key"])
    assert keys == {spec_key({"size": [6, 5, 1], "format": "npy"})}
    for size in ([6], [6, 5, 1, 1, 1], "6x5x", "6 x5", "\u0666x5", [6, 0], "6", True):
        r = svc.http.post("/masks", json={"size": size, "format": "npy"})
        assert r.status_code == 422 and r.json()["detail"].startswith("size: must be"), (size, r.text)
