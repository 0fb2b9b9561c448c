"""Shared test helpers: the CLI as a subprocess, EXR images, and one test per OpenCL
device (as pyopencl's own tests do), so that every device present is checked."""
import os
import pathlib
import signal
import socket
import sqlite3
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest


def run_cli(*args, env=None, cwd=None, timeout=600):
    """Run `python -m stbn.client.cli ARGS` in a subprocess; returns CompletedProcess."""
    full_env = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "stbn.client.cli", *map(str, args)],
                          capture_output=True, text=True, env=full_env, cwd=cwd, timeout=timeout)


@pytest.fixture
def cli():
    return run_cli


@pytest.fixture(autouse=True)
def own_member_cache(tmp_path_factory, monkeypatch):
    """Each test's `stbn scene build` keeps its masks in a cache of its own (in this
    process and the CLI subprocesses it starts), not in the user's: a test that builds
    a scene makes its masks. (Not XDG_CACHE_HOME: PoCL keeps its kernel cache there.)"""
    path = tmp_path_factory.mktemp("member-cache")
    monkeypatch.setenv("STBN_CACHE_DIR", str(path))
    return path


def write_exr(path, pixels):
    """Write (H, W, C) float pixels (or a number: an 8x4 RGB image of it) as a float EXR."""
    import OpenImageIO as oiio
    if np.isscalar(pixels):
        pixels = np.full((4, 8, 3), pixels)
    h, w, c = np.shape(pixels)
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), oiio.ImageSpec(w, h, c, "float")), oiio.geterror()
    assert out.write_image(np.ascontiguousarray(pixels, dtype=np.float32)), out.geterror()
    out.close()
    return path


def _device_ids():
    """(devices for the whole suite, the devices extra's: Intel's CPU runtime and Oclgrind,
    which test_implementations.py checks on a compact set) as 'P:D' specs."""
    try:
        from stbn.kernels.device import checker, find_device, list_devices
        specs = [(index, checker(find_device(index))) for index, _ in list_devices()]
        return [i for i, c in specs if not c], [i for i, c in specs if c]
    except Exception:        # no OpenCL at all: the device tests are reported as skipped
        return [], []


DEVICES, CHECKERS = _device_ids()


@pytest.fixture(params=DEVICES or [pytest.param(None, marks=pytest.mark.skip("no OpenCL device"))])
def device(request):
    """Each OpenCL device present, as a 'P:D' spec that --device accepts."""
    return request.param


def until(predicate, timeout=60, what="condition"):
    """predicate()'s first true value, polled every 50 ms; fails after timeout s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


STBN = [str(pathlib.Path(sys.executable).with_name("stbn"))]   # the installed command


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Child:
    """A command in its own process group (so kill9 takes it and its children whole),
    its output in a log file."""

    def output(self):
        self.log.seek(0)
        return self.log.read()

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.kill9()
        self.log.close()

    def kill9(self):
        """A crash: SIGKILL to the process and its children at once."""
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)


class Service(Child):
    """One `stbn serve` subprocess in its own process group (service and workers)."""

    def __init__(self, cache, *flags, env=None, preexec_fn=None):
        self.cache = pathlib.Path(cache)
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = open(self.cache.parent / f"serve-{self.port}.log", "w+")
        self.proc = subprocess.Popen(
            STBN + ["serve", "--port", str(self.port), "--cache", str(self.cache), *flags],
            env={**os.environ, **(env or {})}, stdout=self.log, stderr=subprocess.STDOUT,
            start_new_session=True, preexec_fn=preexec_fn)
        self.http = httpx.Client(base_url=self.url, timeout=30)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"stbn serve exited: {self.output()}")
            try:
                if self.http.get("/healthz").status_code == 200:
                    return
            except httpx.TransportError:
                time.sleep(0.1)
        raise AssertionError(f"stbn serve did not come up: {self.output()}")

    held = ()

    def stop(self):
        self.http.close()
        for pid in self.held:          # idle when held: nothing of theirs to give back
            os.kill(pid, signal.SIGKILL)
        super().stop()

    def worker_pids(self):
        """The service's worker processes (spawned children; not its resource tracker)."""
        pids = []
        for children in pathlib.Path(f"/proc/{self.proc.pid}/task").glob("*/children"):
            for pid in children.read_text().split():
                try:
                    if b"spawn_main" in pathlib.Path(f"/proc/{pid}/cmdline").read_bytes():
                        pids.append(int(pid))
                except FileNotFoundError:
                    pass
        return pids

    def hold_workers(self, count=1):
        """SIGSTOP the service's worker processes once they are ready (idle, before any
        job): they stay up, so the service and its replicas take new jobs, which stay
        queued until stop()."""
        pids = until(lambda: (lambda p: len(p) == count and all(
            f"worker {pid}: ready" in self.output() for pid in p) and p)(self.worker_pids()),
                     what="the workers to be ready")
        for pid in pids:
            os.kill(pid, signal.SIGSTOP)
        self.held = pids
        return pids

    def generations(self, key):
        with sqlite3.connect(self.cache / "queue.sqlite3") as db:
            return db.execute("SELECT COUNT(*) FROM generations WHERE key = ?", (key,)).fetchone()[0]

    def wait(self, key, timeout=90, seen=None):
        """Poll until ready; `seen` collects (status, progress) of every answer."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            r = self.http.get(f"/masks/{key}")
            assert r.status_code == 200, r.text
            body = r.json()
            if seen is not None:
                seen.append((body["status"], body["progress"]))
            if body["status"] == "ready":
                return body
            assert body["status"] in ("queued", "running"), body
            assert body["files"] == []          # nothing is listed before it is whole
            time.sleep(0.1)
        raise AssertionError(f"{key} not ready after {timeout} s")


def generate_members(plan, folder):
    """Generate every member of a scene plan under folder/KEY, independently of any
    build; returns key -> the member's values as a build reads them."""
    from stbn.generate import generate
    from stbn.scene_output import member_values
    values = {}
    for m in plan["members"]:
        generate(m["spec"], m["key"], folder / m["key"])
        values[m["key"]] = member_values(folder / m["key"], m)
    return values


def request_and_build_agree(cli, manifest, out, url):
    """`stbn scene request` through the service at url and a local `stbn scene build`
    of the same manifest write the same files, byte for byte (under out/remote, out/local)."""
    for command, folder in (("request", "remote"), ("build", "local")):
        extra = ["--server", url] if command == "request" else []
        r = cli("scene", command, str(manifest), "-o", str(out / folder), "-q", *extra)
        assert r.returncode == 0, r.stderr
    local = sorted(p.name for p in (out / "local").iterdir())
    assert local == sorted(p.name for p in (out / "remote").iterdir())
    for name in local:
        assert (out / "local" / name).read_bytes() == (out / "remote" / name).read_bytes(), name


def assert_steps_match(problem, fixed, ids, seed, steps, device=None, deltas_add_up=True):
    """Step the OpenCL swap optimiser beside the NumPy reference (which updates fixed and
    ids in place): the same values, ids, energy, swaps and local energy of every voxel
    (which the OpenCL steps keep up to date where they cache it) after every step.
    deltas_add_up: the energy also changes by exactly the sum of the accepted swaps'
    deltas (not so for a problem that checks only its first taps: its swaps may interact
    through the rest). Returns the swaps made."""
    from stbn.kernels.swap_optimizer import SwapOptimizer
    optimiser = SwapOptimizer(problem, fixed, ids, device)
    energy = problem.energy(fixed)
    assert optimiser.energy() == energy
    swaps = 0
    for step in range(steps):
        accepted, change = problem.step(fixed, ids, seed, step)
        optimiser.step(seed, step)
        got_fixed, got_ids = optimiser.state()
        assert (got_ids == ids).all() and (got_fixed == fixed).all(), f"step {step}"
        assert (optimiser.local_energy() == problem.local_energy(fixed)).all(), f"step {step}"
        new = problem.energy(fixed)
        if deltas_add_up:
            assert new == energy + change and (change < 0 or len(accepted) == 0), f"step {step}"
        energy, swaps = new, swaps + len(accepted)
    assert optimiser.swaps() == swaps and optimiser.energy() == energy
    return swaps

