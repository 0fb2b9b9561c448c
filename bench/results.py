"""Shared by the bench scripts: print a table and keep it in bench/RESULTS.md.

Each script owns one section of RESULTS.md (between its markers) and replaces only
that, so benches can run separately.
"""
import functools
import os
import pathlib
import platform
import json
import resource
import subprocess
import sys
import tempfile
import time

RESULTS = pathlib.Path(__file__).resolve().parent / "RESULTS.md"


def peak_rss_mib():
    """Peak resident memory of this process and its finished children, MiB."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 1024.0


@functools.cache
def compile_package():
    """Bytecode of the stbn modules, as a regular pip install writes it: from an editable
    install with PYTHONDONTWRITEBYTECODE set, every start would compile them (~40 ms).
    Once per bench, before its first timed command."""
    import compileall
    import importlib.util
    for name in ("stbn", "stbn.client", "stbn.kernels", "stbn.service"):
        for folder in importlib.util.find_spec(name).submodule_search_locations:
            compileall.compile_dir(folder, maxlevels=0, quiet=1)


def generate(kind, size, *flags):
    """One `stbn generate KIND --size SIZE --format npy` process, as a user runs it (the
    console script beside this Python): (wall s, its resource usage, its mask.json, its
    mask.npy values)."""
    import numpy as np
    compile_package()
    script = os.path.join(os.path.dirname(sys.executable), "stbn")
    command = [script] if os.path.exists(script) else [sys.executable, "-m", "stbn.client.cli"]
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "mask")
        cmd = [*command, "generate", kind, "--size", size,
               "--format", "npy", "-o", out, "--quiet", *flags]
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - start
        if status != 0:
            raise SystemExit(f"{kind} {size} {flags} failed: {proc.stderr.read().decode()}")
        with open(os.path.join(out, "mask.json")) as f:
            record = json.load(f)
        return wall, usage, record, np.load(os.path.join(out, "mask.npy"))


def table(headers, rows):
    """A Markdown table as text."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


@functools.cache
def machine():
    """The CPU (model, family/model, widest vectors) and the default OpenCL device: a
    figure means little without them (PoCL's kernels ran 2x apart on two 2-core kinds)."""
    info = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                info.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    flags = info.get("flags", "").split()
    vectors = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "no AVX2"
    cpu = (f"{info.get('model name', platform.processor() or platform.machine())} "
           f"(family {info.get('cpu family', '?')} model {info.get('model', '?')}, {vectors})")
    try:
        from stbn.kernels.device import describe, find_device
        device = describe(find_device())
    except Exception as e:          # noqa: BLE001 - the stamp says why
        device = f"no OpenCL device ({e})"
    return f"{cpu}; OpenCL: {device}"


def write_section(name, title, body):
    """Print body and store it as section `name` of RESULTS.md."""
    print(body)
    stamp = (f"_{time.strftime('%Y-%m-%d %H:%M')} on {platform.machine()}, "
             f"{os.cpu_count()} cores, Python {sys.version.split()[0]}; {machine()}_")
    section = f"<!-- {name} -->\n## {title}\n\n{stamp}\n\n{body}\n<!-- /{name} -->"
    text = RESULTS.read_text() if RESULTS.exists() else "# Benchmark results\n"
    start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    if start in text and end in text:
        text = text[:text.index(start)] + section + text[text.index(end) + len(end):]
    else:
        text = text.rstrip() + "\n\n" + section + "\n"
    RESULTS.write_text(text)
