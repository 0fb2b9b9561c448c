"""Mask service bench against a real `stbn serve` (uvicorn) on 127.0.0.1.

Cache hits: requests/s and p50/p99 latency with 32 concurrent keep-alive clients, and
the CPU each request costs the server and the load generator. The load comes from
`wrk` (one thread, C) where it is installed (apt-get install wrk), else from a bare
asyncio HTTP/1.1 client in this process (measured here: 30-38 us of CPU per request
against wrk's 18-22, both under a tenth of the server's): the clients share the
machine's cores with the server. Jobs: time from POST to ready for
64x64x16 scalar masks.

With --celery (needs redis-server and stbn[celery]): `stbn serve --broker` with its
state in a redis-server of its own, jobs per minute for a batch of 32 distinct 64x64x32
masks on 1 `stbn worker` against 2, and cache-hit POSTs with Redis state against
SQLite state, taken in turns in the same run.

    python bench/service.py [--seconds 5] [--clients 32] [--celery]
"""
import argparse
import asyncio
import json
import os
import pathlib
import re
import resource
import shutil
import statistics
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


def cpu_s(pid):
    """CPU seconds (user + system) a process has used so far."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children_cpu_s():
    u = resource.getrusage(resource.RUSAGE_CHILDREN)
    return u.ru_utime + u.ru_stime


def _wrk(port, method, path, clients, seconds, body, headers, folder):
    """(requests/s, p50 ms, p99 ms, non-2xx/3xx answers) from one wrk run."""
    script = pathlib.Path(folder) / "request.lua"
    lines = [f"wrk.method = {json.dumps(method)}", f"wrk.body = {json.dumps(body.decode())}"]
    for name, _, value in (h.partition(": ") for h in headers):
        lines.append(f"wrk.headers[{json.dumps(name)}] = {json.dumps(value)}")
    if body:
        lines.append('wrk.headers["Content-Type"] = "application/json"')
    script.write_text("\n".join(lines) + "\n")
    out = subprocess.run(["wrk", "-t1", f"-c{clients}", f"-d{seconds:g}s", "--latency", "-s", str(script),
                          f"http://127.0.0.1:{port}{path}"], capture_output=True, text=True, check=True).stdout

    def ms(label):
        value, unit = re.search(rf"^\s*{label}\s+([\d.]+)(us|ms|s)\s*$", out, re.M).groups()
        return float(value) * {"us": 1e-3, "ms": 1.0, "s": 1e3}[unit]
    bad = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    return (float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1)), ms("50%"), ms("99%"),
            int(bad.group(1)) if bad else 0)


def load(port, method, path, clients, seconds, body=b"", headers=(), server_pid=None):
    """Keep-alive load on one route: {rps, p50, p99, status, server_us, client_us, tool}.
    server_us and client_us: CPU microseconds per request of the server process and of
    the load generator."""
    head = [f"{method} {path} HTTP/1.1", f"Host: 127.0.0.1:{port}", *headers]
    if body:
        head += ["Content-Type: application/json", f"Content-Length: {len(body)}"]
    request = ("\r\n".join(head) + "\r\n\r\n").encode() + body
    latencies, statuses = asyncio.run(_load(port, request, clients, 0.5))     # warm up; the statuses
    server0 = cpu_s(server_pid) if server_pid else None
    if shutil.which("wrk"):
        with tempfile.TemporaryDirectory() as folder:
            client0 = _children_cpu_s()
            rps, p50, p99, bad = _wrk(port, method, path, clients, seconds, body, headers, folder)
            client = _children_cpu_s() - client0
        status, tool, n = ",".join(map(str, sorted(statuses))) + (f" ({bad} other)" if bad else ""), "wrk", rps * seconds
    else:
        client0 = time.process_time()
        latencies, statuses = asyncio.run(_load(port, request, clients, seconds))
        client = time.process_time() - client0
        latencies.sort()
        pick = lambda q: latencies[min(len(latencies) - 1, int(q * len(latencies)))] * 1e3  # noqa: E731
        n = len(latencies)
        rps, p50, p99, status, tool = n / seconds, pick(0.50), pick(0.99), ",".join(map(str, sorted(statuses))), "asyncio"
    server = (cpu_s(server_pid) - server0) / n * 1e6 if server_pid else float("nan")
    return {"rps": rps, "p50": p50, "p99": p99, "status": status, "server_us": server,
            "client_us": client / n * 1e6, "tool": tool}


HIT_COLUMNS = ["request", "req/s", "p50 ms", "p99 ms", "status", "server CPU us/req", "load gen CPU us/req"]


def hit_row(name, m):
    return [name, f"{m['rps']:.0f}", f"{m['p50']:.1f}", f"{m['p99']:.1f}", m["status"],
            f"{m['server_us']:.0f}", f"{m['client_us']:.0f}"]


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


class Pinger:
    """PING round trips to Redis every 20 ms from a thread while a turn runs: what a hit's
    stamp read waits for at least, on a machine whose cores are shared."""

    def __init__(self, url):
        import redis
        import threading
        self.r, self.rtts, self.stop = redis.Redis.from_url(url), [], threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self.stop.wait(0.02):
            t = time.perf_counter()
            self.r.ping()
            self.rtts.append((time.perf_counter() - t) * 1e3)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()
        self.rtts.sort()

    def text(self):
        return f"{statistics.median(self.rtts):.2f} / {self.rtts[int(0.99 * (len(self.rtts) - 1))]:.1f}"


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
            api = start(stbn, "serve", "--port", str(port), "--cache", f"{tmp}/cache", "--broker", broker)
            http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60)
            wait_up(http)
            worker(broker, f"{tmp}/cache")
            while http.get("/healthz").json()["workers"] < 1:
                time.sleep(0.2)
            batch(http, [1000])                       # kernel build, first connections
            rows_jobs = []
            one = batch(http, range(32))
            rows_jobs.append(["1 worker", f"{one:.1f}", f"{32 / one * 60:.0f}", "1.00"])
            worker(broker, f"{tmp}/cache")
            while http.get("/healthz").json()["workers"] < 2:
                time.sleep(0.2)
            batch(http, [1001, 1002])
            two = batch(http, range(100, 132))
            rows_jobs.append(["2 workers", f"{two:.1f}", f"{32 / two * 60:.0f}", f"{one / two:.2f}"])
            body = json.dumps({**BATCH, "seed": 0}).encode()
            # The same request against the embedded SQLite queue, in turns in this run:
            # the ratio is what this shared machine can tell.
            lport = free_port()
            local_proc = start(stbn, "serve", "--port", str(lport), "--cache", f"{tmp}/local", "--workers", "1")
            local = httpx.Client(base_url=f"http://127.0.0.1:{lport}", timeout=60)
            wait_up(local)
            batch(local, [0])
            hit = http.post("/masks", content=body, headers={"Content-Type": "application/json"})
            servers = {"Redis": (port, api.pid), "SQLite": (lport, local_proc.pid)}
            if args.against:      # another build's API on the same Redis and cache folder
                oport = free_port()
                other = start(args.against, "serve", "--port", str(oport), "--cache", f"{tmp}/cache",
                              "--broker", broker)
                wait_up(httpx.Client(base_url=f"http://127.0.0.1:{oport}", timeout=60))
                servers["Redis, --against"] = (oport, other.pid)
            hits = {state: [] for state in servers}
            for turn in range(args.turns):
                for state, (p, pid) in servers.items():
                    with Pinger(broker) as ping:
                        hits[state].append(load(p, "POST", "/masks", args.clients, args.seconds, body,
                                                server_pid=pid))
                    hits[state][-1]["ping"] = ping.text() if "Redis" in state else "-"
            load_avg = os.getloadavg()[0]
        finally:
            for p in reversed(procs):
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(30)
    label = {"Redis": "Redis state", "SQLite": "SQLite state", "Redis, --against": f"Redis state, {args.against_name}"}
    rows = [hit_row(f"POST /masks hit, {label[state]}, turn {i + 1}", hits[state][i])
            + [hits[state][i]["ping"]] for i in range(args.turns) for state in hits]
    median = {state: {k: statistics.median(m[k] for m in runs) for k in ("rps", "p99", "server_us")}
              for state, runs in hits.items()}
    r = median["Redis"]
    met = r["rps"] >= 2000 and r["p99"] < 30
    text = (f"`stbn serve --broker` (state in redis-server, AOF, appendfsync always), workers "
            f"`stbn worker --cache`, all on this machine's {os.cpu_count()} cores:\n\n"
            "32 distinct 64x64x32 png16 scalar masks, first POST to last ready:\n\n"
            + table(["workers", "batch s", "jobs/min", "speed-up"], rows_jobs)
            + f"\n\nCache-hit POST /masks ({hit.status_code}: a {len(hit.content)} B answer that lists "
              f"{len(hit.json()['files'])} files), "
              f"{args.clients} keep-alive clients, {args.seconds:g} s per turn, load from "
              f"{hits['Redis'][0]['tool']}; one API process each, taken in turns:\n\n"
            + table(HIT_COLUMNS + ["Redis PING p50 / p99 ms meanwhile"], rows)
            + f"\n\nMedians: Redis {r['rps']:.0f} req/s, p99 {r['p99']:.1f} ms, "
              f"{r['server_us']:.0f} us server CPU per hit (= {1e6 / r['server_us']:.0f} hits/s per core); "
              f"SQLite {median['SQLite']['rps']:.0f} req/s, p99 {median['SQLite']['p99']:.1f} ms, "
              f"{median['SQLite']['server_us']:.0f} us. Redis / SQLite req/s: "
              f"{r['rps'] / median['SQLite']['rps']:.2f}."
            + (f" Against `{args.against_name}` (Redis state, same Redis and cache): "
               f"{median['Redis, --against']['rps']:.0f} req/s, {median['Redis, --against']['server_us']:.0f} us "
               f"per hit; this build / that one: {r['rps'] / median['Redis, --against']['rps']:.2f}x req/s, "
               f"{median['Redis, --against']['server_us'] / r['server_us']:.2f}x less CPU per hit."
               if args.against else "")
            + f" Target (>= 2000 req/s and p99 < 30 ms with Redis "
              f"state): {'met' if met else 'not met'} in this run; load average {load_avg:.1f} on "
              f"{os.cpu_count()} cores (other developers' jobs share them)."
            + f"\n\nbench peak RSS {peak_rss_mib():.0f} MiB")
    write_section("service-celery", "Mask service on Celery over Redis", text)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--clients", type=int, default=32)
    ap.add_argument("--turns", type=int, default=3, help="--celery: hit runs per state, in turns")
    ap.add_argument("--celery", action="store_true", help="the Celery/Redis section instead")
    ap.add_argument("--against", help="--celery: the `stbn` executable of another build, also timed")
    ap.add_argument("--against-name", default="the other build", help="what to call it in RESULTS.md")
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
                m = load(port, method, path, args.clients, args.seconds, payload, headers, proc.pid)
                rows.append(hit_row(name, m))
        finally:
            proc.terminate()
            proc.wait(30)
    body = (f"Cache hits, {args.clients} concurrent keep-alive clients, {args.seconds:g} s each, load "
            f"from {m['tool']} (uvicorn, one API process, 1 worker; the load generator shares the "
            f"machine's cores; load average {os.getloadavg()[0]:.1f} at the end):\n\n"
            + table(HIT_COLUMNS, rows)
            + "\n\nPOST to ready (polling every 10 ms) against the job's own engine + analysis + "
              "writing time:\n\n"
            + table(["job", "POST to ready ms", "generate ms"], jobs)
            + f"\n\nbench peak RSS {peak_rss_mib():.0f} MiB")
    write_section("service", "Mask service", body)


if __name__ == "__main__":
    main()
