"""Mask service bench against a real `stbn serve` (uvicorn) on 127.0.0.1.

Cache hits: requests/s and p50/p99 latency with 32 concurrent keep-alive clients
(a bare asyncio HTTP/1.1 client, so the clients take little of the CPU they share with
the server). Jobs: time from POST to ready for 64x64x16 scalar masks.

With --celery (needs redis-server and stbn[celery]): `stbn serve --broker` with its
state in a redis-server of its own, jobs per minute for a batch of 32 distinct 64x64x32
masks on 1 `stbn worker` against 2, and cache-hit POSTs with the state in Redis.

    python bench/service.py [--seconds 5] [--clients 32] [--celery]
"""
import argparse
import asyncio
import json
import os
import pathlib
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

import httpx

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from results import peak_rss_mib, table, write_section  # noqa: E402

SPEC = {"kind": "scalar", "size": [64, 64, 16], "format": "png16"}


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _client(port, request, until, latencies, statuses):
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        while time.perf_counter() < until:
            t = time.perf_counter()
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            length = 0
            for line in head.split(b"\r\n")[1:]:
                name, _, value = line.partition(b":")
                if name.strip().lower() == b"content-length":
                    length = int(value)
            await reader.readexactly(length)
            latencies.append(time.perf_counter() - t)
            statuses.add(int(head.split(b" ", 2)[1]))
    finally:
        writer.close()


async def _load(port, request, clients, seconds):
    latencies, statuses = [], set()
    until = time.perf_counter() + seconds
    await asyncio.gather(*(_client(port, request, until, latencies, statuses) for _ in range(clients)))
    return latencies, statuses


def load(port, method, path, clients, seconds, body=b"", headers=()):
    head = [f"{method} {path} HTTP/1.1", f"Host: 127.0.0.1:{port}", *headers]
    if body:
        head += ["Content-Type: application/json", f"Content-Length: {len(body)}"]
    request = ("\r\n".join(head) + "\r\n\r\n").encode() + body
    asyncio.run(_load(port, request, clients, 0.5))               # warm up
    latencies, statuses = asyncio.run(_load(port, request, clients, seconds))
    latencies.sort()
    pick = lambda q: latencies[min(len(latencies) - 1, int(q * len(latencies)))] * 1e3  # noqa: E731
    return len(latencies) / seconds, pick(0.50), pick(0.99), statuses


def post_to_ready(http, spec):
    t = time.perf_counter()
    r = http.post("/masks", json=spec)
    while r.json()["status"] != "ready":
        assert r.json()["status"] in ("queued", "running"), r.text
        time.sleep(0.01)
        r = http.get(r.json()["url"])
    return time.perf_counter() - t, r.json()


def wait_up(http):
    for _ in range(600):
        try:
            if http.get("/healthz").status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise SystemExit("the service did not come up")


def batch(http, seeds):
    """Seconds from the first POST of 32 distinct 64x64x32 masks to the last ready."""
    t = time.perf_counter()
    keys = [http.post("/masks", json={**BATCH, "seed": s}).json()["key"] for s in seeds]
    for key in keys:
        while (status := http.get(f"/masks/{key}").json()["status"]) != "ready":
            assert status in ("queued", "running"), status
            time.sleep(0.05)
    return time.perf_counter() - t


BATCH = {"kind": "scalar", "size": [64, 64, 32], "format": "png16"}


def celery_main(args):
    stbn = str(pathlib.Path(sys.executable).with_name("stbn"))
    redis_server = shutil.which("redis-server")
    if redis_server is None:
        raise SystemExit("--celery needs redis-server (apt-get install redis-server)")
    procs = []

    def start(*cmd, **kw):
        p = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, **kw)
        procs.append(p)
        return p

    def worker(broker, cache):
        start(stbn, "worker", "--broker", broker, "--cache", cache)

    with tempfile.TemporaryDirectory() as tmp:
        rport, port = free_port(), free_port()
        broker = f"redis://127.0.0.1:{rport}/0"
        try:
            start(redis_server, "--port", str(rport), "--bind", "127.0.0.1", "--dir", tmp,
                  "--appendonly", "yes", "--appendfsync", "always", "--save", "")
            start(stbn, "serve", "--port", str(port), "--cache", f"{tmp}/cache", "--broker", broker)
            http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60)
            wait_up(http)
            worker(broker, f"{tmp}/cache")
            while http.get("/healthz").json()["workers"] < 1:
                time.sleep(0.2)
            batch(http, [1000])                       # kernel build, first connections
            rows = []
            one = batch(http, range(32))
            rows.append(["1 worker", f"{one:.1f}", f"{32 / one * 60:.0f}", "1.00"])
            worker(broker, f"{tmp}/cache")
            while http.get("/healthz").json()["workers"] < 2:
                time.sleep(0.2)
            batch(http, [1001, 1002])
            two = batch(http, range(100, 132))
            rows.append(["2 workers", f"{two:.1f}", f"{32 / two * 60:.0f}", f"{one / two:.2f}"])
            body = json.dumps({**BATCH, "seed": 0}).encode()
            hits = [["POST /masks (ready, 200), Redis state",
                     *load(port, "POST", "/masks", args.clients, args.seconds, body)]]
            # The same request against the embedded SQLite queue, in this run: the ratio
            # is what this shared machine can tell.
            lport = free_port()
            start(stbn, "serve", "--port", str(lport), "--cache", f"{tmp}/local", "--workers", "1")
            local = httpx.Client(base_url=f"http://127.0.0.1:{lport}", timeout=60)
            wait_up(local)
            batch(local, [0])
            hits.append(["POST /masks (ready, 200), SQLite state",
                         *load(lport, "POST", "/masks", args.clients, args.seconds, body)])
        finally:
            for p in reversed(procs):
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(30)
    text = (f"`stbn serve --broker` (state in redis-server, AOF, appendfsync always), workers "
            f"`stbn worker --cache`, all on this machine's {os.cpu_count()} cores:\n\n"
            "32 distinct 64x64x32 png16 scalar masks, first POST to last ready:\n\n"
            + table(["workers", "batch s", "jobs/min", "speed-up"], rows)
            + f"\n\nCache-hit POST /masks (200) with Redis state, {args.clients} keep-alive clients, "
              f"{args.seconds:g} s:\n\n"
            + table(["request", "req/s", "p50 ms", "p99 ms", "status"],
                    [[name, f"{rps:.0f}", f"{p50:.1f}", f"{p99:.1f}", ",".join(map(str, sorted(st)))]
                     for name, rps, p50, p99, st in hits])
            + f"\n\nRedis / SQLite req/s: {hits[0][1] / hits[1][1]:.2f} (load average "
              f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores while it ran)"
            + f"\n\nbench peak RSS {peak_rss_mib():.0f} MiB")
    write_section("service-celery", "Mask service on Celery over Redis", text)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--clients", type=int, default=32)
    ap.add_argument("--celery", action="store_true", help="the Celery/Redis section instead")
    args = ap.parse_args()
    if args.celery:
        return celery_main(args)
    port = free_port()
    stbn = pathlib.Path(sys.executable).with_name("stbn")
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.Popen([str(stbn), "serve", "--port", str(port), "--cache", f"{tmp}/cache",
                                 "--workers", "1"])
        try:
            http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60)
            for _ in range(300):
                try:
                    http.get("/healthz")
                    break
                except httpx.TransportError:
                    time.sleep(0.1)
            jobs = []
            for seed in range(4):      # the first includes the worker's kernel build
                seconds, body = post_to_ready(http, {**SPEC, "seed": seed})
                t = body["timings"]
                jobs.append([f"64x64x16 png16 seed {seed}", f"{seconds * 1e3:.0f}",
                             f"{(t['engine_wall'] + t['analysis'] + t['writing']) * 1e3:.0f}"])
            key = body["key"]
            frame = body["files"][0]
            rows = []
            cases = [("POST /masks (ready, 200)", "POST", "/masks", json.dumps({**SPEC, "seed": 3}).encode(), ()),
                     ("GET /masks/{key}", "GET", f"/masks/{key}", b"", ()),
                     (f"GET file ({frame['bytes']} B, 200)", "GET", frame["url"], b"", ()),
                     ("GET file If-None-Match (304)", "GET", frame["url"], b"",
                      (f'If-None-Match: "{frame["sha256"]}"',))]
            for name, method, path, payload, headers in cases:
                rps, p50, p99, statuses = load(port, method, path, args.clients, args.seconds, payload, headers)
                rows.append([name, f"{rps:.0f}", f"{p50:.1f}", f"{p99:.1f}", ",".join(map(str, sorted(statuses)))])
        finally:
            proc.terminate()
            proc.wait(30)
    body = (f"Cache hits, {args.clients} concurrent keep-alive clients, {args.seconds:g} s each "
            "(uvicorn, one API process, 1 worker; clients share the machine's cores):\n\n"
            + table(["request", "req/s", "p50 ms", "p99 ms", "status"], rows)
            + "\n\nPOST to ready (polling every 10 ms) against the job's own engine + analysis + "
              "writing time:\n\n"
            + table(["job", "POST to ready ms", "generate ms"], jobs)
            + f"\n\nbench peak RSS {peak_rss_mib():.0f} MiB")
    write_section("service", "Mask service", body)


if __name__ == "__main__":
    main()
