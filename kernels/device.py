"""Choosing an OpenCL device and building the engines' programs once per context."""
import functools
import os
import pathlib

import pyopencl as cl

KERNEL_DIR = pathlib.Path(__file__).resolve().parent


class DeviceError(ValueError):
    """The requested device does not exist (message names the field)."""


def _all_devices():
    found = []
    for pi, platform in enumerate(cl.get_platforms()):
        for di, dev in enumerate(platform.get_devices()):
            found.append((f"{pi}:{di}", dev))
    return found


def describe(dev):
    return f"{dev.name.strip()} ({dev.platform.name.strip()}, {dev.version.strip()})"


def list_devices():
    return [(spec, describe(dev)) for spec, dev in _all_devices()]


def find_device(spec=None):
    """A device by spec: 'P:D' indices, 'cpu', 'gpu', or part of its name.

    Without a spec, PYOPENCL_CTX (as pyopencl reads it) or else the first device.
    """
    spec = spec if spec is not None else os.environ.get("PYOPENCL_CTX") or None
    devices = _all_devices()
    if not devices:
        raise DeviceError("device: no OpenCL device found (pip install pocl-binary-distribution)")
    if spec is None:
        return devices[0][1]
    s = str(spec).strip().lower()
    if s.isdigit():                       # PYOPENCL_CTX style: platform index only
        s = f"{s}:0"
    types = {"cpu": cl.device_type.CPU, "gpu": cl.device_type.GPU}
    for index, dev in devices:
        if (s == index or (s in types and dev.type & types[s])
                or (s not in types and s in describe(dev).lower())):
            return dev
    names = ", ".join(f"{i} {describe(d)}" for i, d in devices)
    raise DeviceError(f"device: no OpenCL device matches {spec!r} (available: {names})")


@functools.lru_cache(maxsize=None)
def context_for(dev):
    ctx = cl.Context([dev])
    return ctx, cl.CommandQueue(ctx)


@functools.lru_cache(maxsize=None)
def program(ctx, name, defines=()):
    """Build kernels/NAME.cl for ctx with -D defines. No fast-math: results must be
    bit-exact on every device."""
    source = (KERNEL_DIR / f"{name}.cl").read_text()
    options = ["-cl-std=CL1.2"] + [f"-D{k}={v}" for k, v in defines]
    try:    # pyopencl's binary cache: ~10 ms a program, PoCL's own from source ~65 ms
        from pyopencl.cache import create_built_program_from_source_cached
        return create_built_program_from_source_cached(ctx, source, " ".join(options).encode(),
                                                       ctx.devices)[0]
    except Exception:     # its failures (e.g. no writable cache) raise odd errors: build
        return cl.Program(ctx, source).build(options=options)


@functools.lru_cache(maxsize=None)
def kernels(ctx, name, defines=()):
    """Kernel objects by name: fetching one per call costs ~120 us on PoCL."""
    prg = program(ctx, name, defines)
    return {k.function_name: k for k in prg.all_kernels()}
