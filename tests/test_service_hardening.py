"""The service under hostile use (issue 13): killed workers, bypass attempts, foreign
origins, slow clients, lost data and bad flags, each against a real `stbn serve` on
127.0.0.1 started by the test (helpers from test_service)."""
import hashlib
import http.server
import itertools
import json
import os
import pathlib
import select
import signal
import socket
import sqlite3
import subprocess
import threading
import time

import httpx
import pytest

from stbn.service.hits import CHECK_S
from stbn.spec import spec_key
from test_service import SLOW, STBN, TINY, Service, _free_port, check_files, cli, svc  # noqa: F401 (svc: the shared fixture)
from conftest import until, write_exr


@pytest.mark.slow
def test_a_worker_killed_while_idle_does_not_wedge_the_api(tmp_path):
    s = Service(tmp_path / "cache", "--workers", "1")
    try:
        [pid] = until(lambda: s.worker_pids(), what="a worker")
        time.sleep(1.5)                    # idle: asleep, waiting for a wake-up
        os.kill(pid, signal.SIGKILL)       # as the OOM killer would
        until(lambda: [p for p in s.worker_pids() if p != pid], what="the replacement worker")
        spec = {**TINY, "seed": 31}
        r = s.http.post("/masks", json=spec, timeout=10)
        assert r.status_code in (200, 202), r.text
        assert s.http.get("/healthz", timeout=5).json()["workers"] == 1
        s.wait(spec_key(spec))
    finally:
        s.stop()


def test_envmap_kind_spelled_with_an_escape_still_gets_the_image_checks(svc, tmp_path):
    # No --image-dir: no image is read, however "envmap" is spelled in the JSON.
    body = b'{"kind": "\\u0065nvmap", "size": [8, 8, 2], "iterations": 10, "image": "/etc/passwd"}'
    r = svc.http.post("/masks", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert r.json()["detail"] == "image: this server reads no images (start it with --image-dir DIR)"


@pytest.mark.slow
def test_image_errors_reveal_no_path_existence_or_content(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    write_exr(images / "sky.exr", 1.0)
    (images / "notes.exr").write_text("SECRET-CONTENT of a file that is no image\n")
    write_exr(tmp_path / "outside.exr", 1.0)
    (images / "link.exr").symlink_to(tmp_path / "outside.exr")
    env = {"kind": "envmap", "size": [8, 8, 2], "iterations": 10, "format": "npy"}
    s = Service(tmp_path / "cache", "--image-dir", str(images))
    try:
        s.hold_workers()                   # the accepted job stays queued
        answers = {}
        for name in ("missing.exr", "notes.exr", "../outside.exr", "link.exr", str(images / "sky.exr"),
                     "sky.exr\0", "\ud800.exr", "."):
            r = s.http.post("/masks", content=json.dumps({**env, "image": name}),   # \ud800 escaped
                            headers={"content-type": "application/json"})
            assert r.status_code == 422, (name, r.text)
            detail = r.json()["detail"]
            assert detail.startswith("image: ") and str(tmp_path) not in detail and "SECRET" not in detail
            answers[name] = detail
        assert answers["missing.exr"] == answers["notes.exr"] == answers["."]   # exists or not: one answer
        r = s.http.post("/masks", json={**env, "image": "sky.exr", "image_sha256": "0" * 64})
        assert r.status_code == 422 and str(tmp_path) not in r.text and r.json()["detail"].startswith("image_sha256: ")
        assert s.http.post("/masks", json={**env, "image": "sky.exr"}).status_code == 202
    finally:
        s.stop()


def test_a_token_file_without_tokens_refuses_to_start(tmp_path):
    tokens = tmp_path / "tokens"
    tokens.write_text("# the service's tokens\n\n   \n# (all removed)\n")
    r = subprocess.run(STBN + ["serve", "--port", str(_free_port()), "--cache", str(tmp_path / "cache"),
                               "--token-file", str(tokens)], env={**os.environ, "STBN_TOKENS": ""},
                       capture_output=True, text=True, timeout=30)   # starting open would time out
    assert r.returncode == 2
    assert r.stderr.strip() == f"stbn: error: --token-file: {tokens} holds no tokens (only comments or blank lines)"


def test_without_tokens_foreign_hosts_and_non_json_posts_are_refused(svc):
    spec = {**TINY, "seed": 41}
    key = spec_key(spec)
    # A cross-site form or text/plain POST is a "simple" request: browsers send it anywhere.
    r = svc.http.post("/masks", content=json.dumps(spec), headers={"content-type": "text/plain"})
    assert r.status_code == 415 and r.json()["detail"] == "content-type: must be application/json"
    assert svc.http.get(f"/masks/{key}").status_code == 404
    # DNS rebinding: the browser talks to 127.0.0.1 but sends the attacker's name as Host.
    evil = {"host": f"rebind.example:{svc.port}"}
    r = svc.http.post("/masks", json=spec, headers=evil)
    assert r.status_code == 403 and r.json()["detail"].startswith("host: ")
    r = svc.http.post("/masks", json=spec, headers={"content-type": "application/json; charset=utf-8"})
    assert r.status_code == 202
    svc.wait(key)
    assert svc.http.delete(f"/masks/{key}", headers=evil).status_code == 403
    assert svc.http.get(f"/masks/{key}", headers=evil).status_code == 403
    assert svc.http.get(f"/masks/{key}").json()["status"] == "ready"
    for host in (f"localhost:{svc.port}", f"127.0.0.1:{svc.port}", "127.0.0.1"):
        assert svc.http.get(f"/masks/{key}", headers={"host": host}).status_code == 200
    assert svc.http.delete(f"/masks/{key}", headers={"host": f"localhost:{svc.port}"}).status_code == 204


class _Recorder(http.server.ThreadingHTTPServer):
    """A hostile server for the client: answers GET paths from `pages` and records the
    headers of every request."""

    def __init__(self, pages):
        self.pages, self.seen = pages, []
        recorder = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):
                recorder.seen.append((self.path, dict(self.headers)))
                body = recorder.pages.get(self.path)
                self.send_response(200 if body is not None else 404)
                self.send_header("content-type", "application/json")
                self.send_header("content-length", str(len(body or b"")))
                self.end_headers()
                self.wfile.write(body or b"")

            def log_message(self, *args):
                pass

        super().__init__(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server_address[1]}"
        threading.Thread(target=self.serve_forever, daemon=True).start()


@pytest.mark.slow
def test_the_client_sends_its_token_to_the_server_origin_only(tmp_path):
    data = b"bytes of a file listed on another origin"
    other = _Recorder({"/loot": data})
    key = "ab" * 32
    resource = {"key": key, "status": "ready", "files": [
        {"name": "mask.npy", "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest(),
         "url": f"{other.url}/loot"}]}
    server = _Recorder({f"/masks/{key}": json.dumps(resource).encode()})
    try:
        r = cli("fetch", key, "--server", server.url, "--token", "s3cret", "-o", str(tmp_path / "out"))
        assert r.returncode == 0, r.stderr
        assert (tmp_path / "out" / "mask.npy").read_bytes() == data
        assert [h.get("Authorization") for _, h in server.seen] == ["Bearer s3cret"]
        assert [p for p, _ in other.seen] == ["/loot"]
        assert "Authorization" not in other.seen[0][1]
    finally:
        other.shutdown()
        server.shutdown()


def _connect(svc):
    return socket.create_connection(("127.0.0.1", svc.port), timeout=10)


def _cut_off_after(sock, trickle=b"", seconds=12.0):
    """Send `trickle` a byte every 0.2 s (nothing if empty) until the server answers or
    closes; returns (seconds it took, what it answered). AssertionError if it never does."""
    start = time.monotonic()
    answer = b""
    for i in itertools.count():
        if time.monotonic() - start > seconds:
            raise AssertionError(f"the server kept the connection open for {seconds} s")
        try:
            if trickle:
                sock.sendall(trickle[i % len(trickle):i % len(trickle) + 1])
            if select.select([sock], [], [], 0.2)[0]:
                data = sock.recv(65536)
                if not data:
                    return time.monotonic() - start, answer
                answer += data
        except (ConnectionResetError, BrokenPipeError):
            return time.monotonic() - start, answer


@pytest.fixture(scope="module")
def tight(tmp_path_factory):
    """A service that gives clients 2 s per request, with at most 400 descriptors."""
    import resource
    def limit():
        resource.setrlimit(resource.RLIMIT_NOFILE, (400, 400))
    s = Service(tmp_path_factory.mktemp("tight") / "cache", "--workers", "1", "--client-timeout", "2",
                preexec_fn=limit)
    yield s
    s.stop()


@pytest.mark.slow
def test_idle_and_trickling_clients_are_cut_off(tight):
    idle = _connect(tight)
    took, answer = _cut_off_after(idle)
    assert 1.5 < took < 6 and answer.startswith(b"HTTP/1.1 408"), answer
    head = _connect(tight)
    head.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n")
    took, answer = _cut_off_after(head, trickle=b"X-Slow: yes\r\n")
    assert took < 6 and answer.startswith(b"HTTP/1.1 408"), answer
    body = _connect(tight)
    body.sendall(b"POST /masks HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                 b"Content-Length: 200\r\n\r\n{")
    took, _ = _cut_off_after(body, trickle=b" ")
    assert took < 6
    for s in (idle, head, body):
        s.close()
    assert tight.http.get("/healthz").status_code == 200


def test_huge_request_heads_are_refused(tight):
    with _connect(tight) as s:
        try:
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Big: " + b"a" * (1 << 20) + b"\r\n\r\n")
        except (ConnectionResetError, BrokenPipeError):
            pass                               # cut off while sending: refused too
        _, answer = _cut_off_after(s)
        assert answer == b"" or answer.startswith(b"HTTP/1.1 431"), answer[:100]
    r = tight.http.get("/healthz", headers={"X-Fine": "a" * 8000})
    assert r.status_code == 200


@pytest.mark.slow
def test_a_flood_of_held_sockets_gets_503_not_500_and_passes(tight):
    spec = {**TINY, "seed": 61}
    tight.http.post("/masks", json=spec)
    url = tight.wait(spec_key(spec))["files"][0]["url"]
    flood = [_connect(tight) for _ in range(500)]     # more than the server's 400 descriptors
    try:
        with httpx.Client(base_url=tight.url, timeout=5) as fresh:
            try:
                status = fresh.get(url).status_code
            except httpx.TransportError:                 # refused at once is fine too
                status = None
        assert status in (None, 200, 503)
        time.sleep(3)                                   # the held sockets time out (2 s)
        assert tight.http.get(url).status_code == 200
        assert tight.http.get("/healthz").status_code == 200
    finally:
        for s in flood:
            s.close()


@pytest.mark.slow
def test_a_regenerated_exr_or_tiff_has_the_same_bytes_and_etag(svc):
    for fmt in ("exr-half", "tiff16"):
        spec = {**TINY, "seed": 71, "format": fmt, "layout": "stack"}
        key = spec_key(spec)
        svc.http.post("/masks", json=spec)
        first = svc.wait(key)["files"]
        assert svc.http.delete(f"/masks/{key}").status_code == 204      # evicted
        time.sleep(1.1)                                                  # a new second on the clock
        assert svc.http.post("/masks", json=spec).status_code == 202
        again = svc.wait(key)["files"]
        assert again[0]["name"] == first[0]["name"] == ("mask.exr" if fmt.startswith("exr") else "mask.tif")
        assert again[0]["sha256"] == first[0]["sha256"]
        r = svc.http.get(again[0]["url"])
        assert r.headers["etag"] == f'"{first[0]["sha256"]}"' and "immutable" in r.headers["cache-control"]
        # mask.json holds this run's timings, so it may differ: it is never "immutable".
        record = svc.http.get(again[-1]["url"])
        assert again[-1]["name"] == "mask.json" and "immutable" not in record.headers["cache-control"]


def test_minus_zero_is_the_same_mask_as_zero(svc):
    base = {**TINY, "kind": "vector", "iterations": 0, "seed": 81}
    keys = set()
    for field in ("temporal_weight", "time_budget"):
        for zero in (0.0, -0.0, 0):
            r = svc.http.post("/masks", json={**base, field: zero})
            assert r.status_code in (200, 202), r.text
            keys.add((field, r.json()["key"]))
            assert r.json()["spec"][field] == 0 and str(r.json()["spec"][field]) == "0.0"
    assert len({k for _, k in keys}) == 2          # one key per field: its zeros are one value


def test_huge_integers_in_float_fields_are_422(svc):
    for body in ({**TINY, "sigma": 10**400}, {**TINY, "sigma_z": -10**400},
                 {**TINY, "kind": "vector", "temporal_weight": 10**400},
                 {**TINY, "kind": "vector", "time_budget": 10**400},
                 {**TINY, "kind": "unitvec", "tap_cut": 10**400}):
        r = svc.http.post("/masks", json=body)
        assert r.status_code == 422, (body, r.status_code)
        assert " must be in " in r.json()["detail"]


@pytest.mark.slow
def test_bad_server_flags_refuse_to_start(tmp_path):
    for flags, line in ((["--lease-seconds", "nan"], "--lease-seconds: must be in [1, 86400], got nan"),
                        (["--lease-seconds", "inf"], "--lease-seconds: must be in [1, 86400], got inf"),
                        (["--lease-seconds", "0.05"], "--lease-seconds: must be in [1, 86400], got 0.05"),
                        (["--max-sigma", "nan"], "--max-sigma: must be a number > 0, got nan"),
                        (["--max-sigma", "0"], "--max-sigma: must be a number > 0, got 0"),
                        (["--max-queue", "-5"], "--max-queue: must be >= 1, got -5"),
                        (["--max-voxels", "-1"], "--max-voxels: must be >= 1, got -1"),
                        (["--max-iterations", "-1"], "--max-iterations: must be >= 0, got -1"),
                        (["--client-timeout", "nan"], "--client-timeout: must be in [0.1, 3600] seconds, got nan")):
        r = subprocess.run(STBN + ["serve", "--port", str(_free_port()), "--cache", str(tmp_path / "cache"), *flags],
                           capture_output=True, text=True, timeout=20)   # starting anyway would time out
        assert (r.returncode, r.stderr) == (2, f"stbn: error: {line}\n"), flags


@pytest.mark.slow
def test_a_bad_server_url_is_a_usage_error(tmp_path):
    for url in ("http://[::1", "ftp://127.0.0.1/", "file:///etc/passwd", "not-a-url", "http://"):
        for args in (["status", "ab" * 32], ["fetch", "ab" * 32, "-o", str(tmp_path / "o")],
                     ["request", "scalar", "-o", str(tmp_path / "o")]):
            r = cli(*args, "--server", url)
            assert (r.returncode, r.stderr) == (2, f"stbn: error: server: must be an http:// or https:// URL, "
                                                   f"got {url!r}\n"), (url, args, r.stderr)


def test_head_ranges_and_if_range(svc):
    spec = {**TINY, "seed": 91}
    key = spec_key(spec)
    svc.http.post("/masks", json=spec)
    svc.wait(key)
    head = svc.http.head(f"/masks/{key}")
    assert head.status_code == 200 and head.content == b""
    assert int(head.headers["content-length"]) == len(svc.http.get(f"/masks/{key}").content)
    url = f"/masks/{key}/files/mask.npy"
    full = svc.http.get(url)
    etag, data = full.headers["etag"], full.content
    head = svc.http.head(url)
    assert head.status_code == 200 and head.content == b"" and head.headers["etag"] == etag
    assert int(head.headers["content-length"]) == len(data)
    assert svc.http.head(f"/masks/{'0' * 64}/files/mask.npy").status_code == 404
    # An invalid range is ignored (RFC 9110 14.2): the whole file, 200.
    r = svc.http.get(url, headers={"Range": "bytes=10-5"})
    assert r.status_code == 200 and r.content == data
    assert svc.http.get(url, headers={"Range": f"bytes={len(data)}-"}).status_code == 416
    # If-Range: the range only while the file is the one the client has.
    r = svc.http.get(url, headers={"Range": "bytes=2-5", "If-Range": etag})
    assert r.status_code == 206 and r.content == data[2:6]
    for other in ('"' + "0" * 64 + '"', "W/" + etag, "Tue, 15 Dec 2026 00:00:00 GMT"):
        r = svc.http.get(url, headers={"Range": "bytes=2-5", "If-Range": other})
        assert r.status_code == 200 and r.content == data, other


@pytest.mark.slow
def test_a_server_error_is_one_json_line_and_closes_the_connection(tmp_path):
    s = Service(tmp_path / "cache", "--api-only")
    try:
        with sqlite3.connect(s.cache / "queue.sqlite3") as db:
            db.execute("DROP TABLE masks")            # a broken database under a live service
        with socket.create_connection(("127.0.0.1", s.port), timeout=10) as c:
            c.sendall(f"GET /masks/{'0' * 64} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode())
            _, answer = _cut_off_after(c)
        head, _, body = answer.partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 500") and b"\r\nconnection: close" in head.lower(), head
        assert json.loads(body)["detail"].startswith("server: internal error (OperationalError)")
        assert "Traceback" in s.output()                # the log has the whole story
    finally:
        s.stop()


@pytest.mark.slow
def test_a_bit_flip_in_mask_json_is_never_adopted(svc):
    spec = {**TINY, "seed": 3}
    key = spec_key(spec)
    svc.http.post("/masks", json=spec)
    svc.wait(key)
    path = svc.cache / "entries" / key / "mask.json"
    text = path.read_bytes()
    at = text.index(b'"seed": 3') + len(b'"seed": ')
    path.write_bytes(text[:at] + bytes([text[at] ^ 1]) + text[at + 1:])     # '3' -> '2'
    assert b'"seed": 2' in path.read_bytes()
    time.sleep(CHECK_S)         # until then hits get the answer checked before the flip
    assert svc.http.get(f"/masks/{key}").json()["status"] in ("queued", "running")    # detected
    body = svc.wait(key)
    record = svc.http.get(body["files"][-1]["url"]).json()
    assert record["spec"]["seed"] == 3 and record["key"] == key
    assert svc.generations(key) == 2                                  # made again, not adopted


@pytest.mark.slow
def test_a_file_changed_while_it_streams_never_comes_back_whole(svc):
    spec = {"kind": "vector", "dim": 4, "size": [256, 128, 16], "iterations": 0, "start": "random",
            "format": "npy", "seed": 8}
    key = spec_key(spec)
    svc.http.post("/masks", json=spec)
    f = svc.wait(key, timeout=120)["files"][0]
    assert f["bytes"] > 8_000_000
    path = svc.cache / "entries" / key / f["name"]
    with socket.socket() as c:
        c.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16384)    # the client reads slowly
        c.connect(("127.0.0.1", svc.port))
        c.sendall(f"GET {f['url']} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n".encode())
        got = c.recv(65536)
        with open(path, "r+b") as out:                 # in place, as a faulty disk or a person would
            out.seek(f["bytes"] - 1)
            last = out.read(1)
            out.seek(f["bytes"] - 1)
            out.write(bytes([last[0] ^ 0xFF]))
        c.settimeout(30)
        while True:
            block = c.recv(1 << 20)
            if not block:
                break
            got += block
    head, _, data = got.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 200")
    assert len(data) < f["bytes"] or hashlib.sha256(data).hexdigest() == f["sha256"]
    assert len(data) < f["bytes"]                # cut off: the change came before the last block
    body = svc.wait(key, timeout=120)            # and the mask is made again
    check_files(svc, body)


def _write_half_lit_exr(path, left):
    """An uncompressed 16x8 EXR lit on its left or right half: same bytes count either way."""
    import numpy as np
    import OpenImageIO as oiio
    pixels = np.full((8, 16, 3), 0.05, dtype=np.float32)
    (pixels[:, :8] if left else pixels[:, 8:])[...] = 4.0
    spec = oiio.ImageSpec(16, 8, 3, "float")
    spec.attribute("compression", "none")
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), spec)
    out.write_image(pixels)
    out.close()


@pytest.mark.slow
def test_an_image_replaced_with_the_same_size_and_mtime_is_read_anew(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    sky = images / "sky.exr"
    _write_half_lit_exr(sky, left=True)
    before = sky.stat()
    env = {"kind": "envmap", "size": [8, 8, 2], "iterations": 10, "format": "npy", "image": "sky.exr"}
    s = Service(tmp_path / "cache", "--workers", "1", "--image-dir", str(images))
    try:
        first = s.wait(s.http.post("/masks", json=env).json()["key"])
        _write_half_lit_exr(tmp_path / "new.exr", left=False)
        sky.write_bytes((tmp_path / "new.exr").read_bytes())            # as `cp -p new.exr sky.exr`
        os.utime(sky, ns=(before.st_atime_ns, before.st_mtime_ns))
        assert (sky.stat().st_size, sky.stat().st_mtime_ns) == (before.st_size, before.st_mtime_ns)
        second = s.wait(s.http.post("/masks", json=env).json()["key"])
        assert second["key"] != first["key"]
        served = s.http.get(f"/masks/{second['key']}/files/mask.npy").content
        # Specs, answers and records name the image as the client did, never by a server path.
        assert second["spec"]["image"] == "sky.exr"
        assert str(tmp_path) not in s.http.get(second["files"][-1]["url"]).text
        assert str(tmp_path) not in s.http.get("/masks").text
    finally:
        s.stop()
    local = cli("generate", "envmap", "--image", str(sky), "--size", "8x8x2", "--iterations", "10",
                "--format", "npy", "-o", str(tmp_path / "local"), "-q")
    assert local.returncode == 0, local.stderr
    assert served == (tmp_path / "local" / "mask.npy").read_bytes()    # made from the new pixels


def _on_disk(cache):
    """Bytes of every file under entries/, staging folders included."""
    return sum(p.stat().st_size for p in (cache / "entries").rglob("*") if p.is_file())


@pytest.mark.slow
def test_a_lost_or_broken_queue_file_is_rebuilt_from_the_entries(tmp_path):
    cache = tmp_path / "cache"
    specs = [{**TINY, "seed": 120 + n} for n in range(2)]
    a = Service(cache, "--workers", "1")
    try:
        for spec in specs:
            a.http.post("/masks", json=spec)
        bodies = [a.wait(spec_key(spec)) for spec in specs]
        a.kill9()                                     # leaves queue.sqlite3-wal and -shm
    finally:
        a.stop()
    leftover = cache / "entries" / f".{spec_key(specs[0])}.x1y2z3"   # a killed worker's staging
    leftover.mkdir()
    (leftover / "mask.npy").write_bytes(b"half written")
    os.utime(leftover, (time.time() - 60, time.time() - 60))
    for damage in ("deleted", "garbage"):
        db = cache / "queue.sqlite3"
        if damage == "deleted":
            db.unlink()
            assert (cache / "queue.sqlite3-wal").exists()      # stale beside no database
        else:
            db.write_bytes(b"not a database, whatever happened to it\n" * 200)
        b = Service(cache, "--workers", "1")
        try:
            health = b.http.get("/healthz").json()
            assert health["jobs"]["ready"] == 2, (damage, health)
            assert health["cache_bytes"] == _on_disk(cache)   # every byte on disk is counted
            for body in bodies:
                again = b.http.get(f"/masks/{body['key']}").json()
                assert again["status"] == "ready" and again["files"] == body["files"]
            assert not leftover.exists()
        finally:
            b.stop()


@pytest.mark.slow
def test_a_worker_killed_while_writing_then_deleted_leaves_no_staging(tmp_path):
    s = Service(tmp_path / "cache", "--workers", "1", "--lease-seconds", "1")
    try:
        spec = {**SLOW, "seed": 130}
        key = spec_key(spec)
        s.http.post("/masks", json=spec)
        until(lambda: s.http.get(f"/masks/{key}").json()["phase"], what="the job to run")
        staging = s.cache / "entries" / f".{key}.abc123"       # what it leaves when killed writing
        staging.mkdir()
        (staging / "mask.npy").write_bytes(b"\0" * 1000)
        for pid in s.worker_pids():
            os.kill(pid, signal.SIGKILL)
        assert s.http.delete(f"/masks/{key}").json()["status"] == "cancelled"
        until(lambda: not staging.exists(), timeout=10, what="the staging folder to go")
        assert not list((s.cache / "entries").glob(f"*{key}*"))
    finally:
        s.stop()


@pytest.fixture
def small_disk(tmp_path):
    """A real 4 MiB file system (tmpfs; mounting needs root, else the test is skipped)."""
    where = tmp_path / "disk"
    where.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(where)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {r.stderr.strip()}")
    yield where
    subprocess.run(["umount", "-l", str(where)], check=False)


def _fill(disk):
    """Take every free byte of the file system."""
    with open(disk / "ballast", "wb", buffering=0) as f:
        for block in (65536, 1):
            try:
                while True:
                    f.write(b"\0" * block)
            except OSError:
                pass


@pytest.mark.slow
def test_a_full_disk_still_serves_and_workers_back_off(small_disk):
    s = Service(small_disk / "cache", "--workers", "1", "--lease-seconds", "1")
    try:
        spec = {**TINY, "seed": 140}
        key = spec_key(spec)
        s.http.post("/masks", json=spec)
        body = s.wait(key)
        [worker] = s.worker_pids()
        waiting = s.http.post("/masks", json={**TINY, "seed": 141, "size": [64, 64, 16]}).json()["key"]
        _fill(small_disk)
        seen = set()
        for _ in range(20):                # uses are recorded every lease / 4: that must fail
            time.sleep(0.25)               # quietly, not the GET
            check_files(s, s.http.get(f"/masks/{key}").json())
            assert s.http.head(body["files"][0]["url"]).status_code == 200
            seen.update(s.worker_pids())
        assert seen == {worker}                           # no crash loop: it waits, longer each time
        assert "disk is full; trying again in 2 s" in s.output()
        r = s.http.post("/masks", json={**TINY, "seed": 143})
        assert r.status_code == 503 and r.json()["detail"].startswith("storage: "), r.text
        assert s.http.get("/healthz").status_code == 200
        (small_disk / "ballast").unlink()                 # room again: the waiting job is made
        s.wait(waiting, timeout=120)
    finally:
        s.stop()


@pytest.mark.slow
def test_a_scene_on_a_full_disk_is_refused_and_queues_nothing(small_disk):
    s = Service(small_disk / "cache")
    try:
        s.hold_workers()
        _fill(small_disk)
        manifest = {"tile": [8, 8], "pass": [{"name": "a", "sampling": "scalar", "depth": 2}]}
        r = s.http.post("/scenes", json=manifest)
        assert r.status_code == 503 and r.json()["detail"].startswith("storage: "), r.text
        assert s.http.get("/masks").json()["total"] == 0
        assert list((small_disk / "cache" / "scenes").iterdir()) == []     # no half-written record
        (small_disk / "ballast").unlink()
        assert s.http.post("/scenes", json=manifest).status_code == 202
        assert s.http.get("/scenes").json()["total"] == 1
    finally:
        s.stop()


@pytest.mark.slow
def test_a_failed_job_has_one_line_in_its_row_and_a_traceback_in_the_log(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    _write_half_lit_exr(images / "sky.exr", left=True)
    env = {"kind": "envmap", "size": [8, 8, 2], "iterations": 10, "format": "npy", "image": "sky.exr"}
    a = Service(tmp_path / "cache", "--image-dir", str(images))
    try:
        a.hold_workers()
        key = a.http.post("/masks", json=env).json()["key"]         # queued; nobody runs it yet
    finally:
        a.stop()
    _write_half_lit_exr(images / "sky.exr", left=False)             # not the image of that key now
    b = Service(tmp_path / "cache", "--workers", "1", "--image-dir", str(images))
    try:
        body = until(lambda: (lambda r: r if r["status"] == "failed" else None)(
            b.http.get(f"/masks/{key}").json()), what="the job to fail")
        assert body["error"].startswith("SpecError: image_sha256: ") and "\n" not in body["error"]
        log = until(lambda: "Traceback" in b.output() and b.output(), timeout=10, what="the traceback")
        assert f"job {key} failed" in log
    finally:
        b.stop()
