"""Choosing an OpenCL device and building the engines' programs once per context."""
import functools
import logging
import mmap
import os
import pathlib
import warnings
from importlib import metadata

import numpy as np
import pyopencl as cl

KERNEL_DIR = pathlib.Path(__file__).resolve().parent
log = logging.getLogger("stbn.kernels")
# A build log is for developers: program() logs it at DEBUG. pyopencl would also warn
# about every non-empty one (again on each binary-cache hit), on a user's terminal or a
# worker's log at WARNING.
warnings.filterwarnings("ignore", category=cl.CompilerWarning)


def _name_intel_runtime():
    """Intel's CPU runtime from PyPI (intel-opencl-rt, in the devices extra) ships an ICD
    file holding a conda placeholder path that pip never fills in, so the ICD loader
    cannot find it: name its library in OCL_ICD_FILENAMES, which pyopencl's loader reads
    at its first call, besides its vendor folders (PoCL's and Oclgrind's wheels put their
    ICD files in pyopencl's own). Left alone where the user set either variable."""
    if "OCL_ICD_FILENAMES" in os.environ or "OCL_ICD_VENDORS" in os.environ:
        return
    try:
        files = metadata.distribution("intel-opencl-rt").files or []
    except metadata.PackageNotFoundError:
        return
    libs = [p.locate() for p in files if p.name == "libintelocl.so"]
    libs = [str(pathlib.Path(lib).resolve()) for lib in libs if pathlib.Path(lib).exists()]
    if libs:
        os.environ["OCL_ICD_FILENAMES"] = libs[0]


_name_intel_runtime()
# Implementations the devices extra brings to check the kernels: Oclgrind (a simulator,
# orders of magnitude slower) and Intel's CPU runtime (the engines are tuned on PoCL).
# They come after every other device for the default and for 'cpu'; 'cpu' and 'gpu'
# never pick the simulator (it calls itself both); a name or an index picks either.
SIMULATOR = "Oclgrind"
CHECKERS = (SIMULATOR, "Intel(R) OpenCL")


class DeviceError(ValueError):
    """The requested device does not exist (message names the field)."""


def _all_devices():
    found = []
    for pi, platform in enumerate(cl.get_platforms()):
        for di, dev in enumerate(platform.get_devices()):
            found.append((f"{pi}:{di}", dev))
    return found


def simulated(dev):
    return dev.platform.name.strip() == SIMULATOR


def debian_pocl(dev):
    """Debian's build of PoCL (pocl-opencl-icd, another LLVM), a checker too: its
    platform has the name of PyPI's PoCL, its version says which."""
    return "+debian" in dev.platform.version


def checker(dev):
    """One of the CHECKERS' devices, or Debian's PoCL (not picked by default)."""
    return dev.platform.name.strip() in CHECKERS or debian_pocl(dev)


def _by_preference(devices):
    """(spec, device) pairs, the CHECKERS' devices last (a stable sort: the loader's
    order otherwise)."""
    return sorted(devices, key=lambda d: checker(d[1]))


def describe(dev):
    return f"{dev.name.strip()} ({dev.platform.name.strip()}, {dev.version.strip()})"


def list_devices():
    return [(spec, describe(dev)) for spec, dev in _all_devices()]


def find_device(spec=None):
    """A device by spec: 'P:D' indices, 'cpu', 'gpu', or part of its name.

    Without a spec, PYOPENCL_CTX (as pyopencl reads it) or else the first device, where
    the CHECKERS' come last; 'cpu', 'gpu' and names pick in that order too.
    """
    spec = spec if spec is not None else os.environ.get("PYOPENCL_CTX") or None
    found = _all_devices()
    devices = _by_preference(found)
    if not devices:
        raise DeviceError("device: no OpenCL device found (pip install pocl-binary-distribution)")
    if spec is None:
        return devices[0][1]
    s = str(spec).strip().lower()
    if s.isdigit():                       # PYOPENCL_CTX style: platform index only
        s = f"{s}:0"
    types = {"cpu": cl.device_type.CPU, "gpu": cl.device_type.GPU}
    for index, dev in devices:
        if (s == index or (s in types and dev.type & types[s] and not simulated(dev))
                or (s not in types and s in describe(dev).lower())):
            return dev
    names = ", ".join(f"{i} {describe(d)}" for i, d in found)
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
        prg = create_built_program_from_source_cached(ctx, source, " ".join(options).encode(),
                                                      ctx.devices)[0]
    except Exception:     # its failures (e.g. no writable cache) raise odd errors: build
        prg = cl.Program(ctx, source).build(options=options)
    for dev in ctx.devices:
        text = build_log(prg, dev)
        if text:
            log.debug("build of %s.cl %s on %s said:\n%s", name, " ".join(options),
                      describe(dev), text)
    return prg


def build_log(prg, dev):
    """What the compiler said building prg for dev, stripped ('' when nothing)."""
    try:
        return prg.get_build_info(dev, cl.program_build_info.LOG).strip()
    except cl.Error:
        return ""


class _Kernels(dict):
    """Kernel objects of a program, each made at its first use: Oclgrind cannot make
    rank_batches (an always_inline function with restrict pointers leaves an LLVM
    intrinsic it does not know), which it never runs (one compute unit)."""

    def __init__(self, prg):
        super().__init__()
        self.prg = prg

    def __missing__(self, name):
        self[name] = cl.Kernel(self.prg, name)
        return self[name]


@functools.lru_cache(maxsize=None)
def kernels(ctx, name, defines=()):
    """Kernel objects by name: fetching one per call costs ~120 us on PoCL."""
    return _Kernels(program(ctx, name, defines))


# Buffers from this size on get huge pages on a CPU device: a void-and-cluster step
# touches ~40 voxels spread over a whole volume, and with 4 KiB pages nearly every one
# is a TLB miss once the scores outgrow the TLB's reach (a few MiB). Measured on
# 256x256x64: the engine 25% faster.
HUGE_MIN = 4 << 20
_HUGE = 2 << 20


def buffer(ctx, nbytes=None, hostbuf=None, read_only=False):
    """A device buffer of nbytes, or holding a copy of hostbuf.

    On a CPU device a large one is host memory the kernels use in place
    (USE_HOST_PTR: PoCL and other CPU runtimes do not copy an aligned pointer),
    mapped with transparent huge pages where the OS offers them (Linux madvise). Where
    it does not, this is an ordinary buffer; the bytes the kernels compute are the same.
    """
    mf = cl.mem_flags
    flags = mf.READ_ONLY if read_only else mf.READ_WRITE
    if hostbuf is not None:
        hostbuf = np.ascontiguousarray(hostbuf)
        nbytes = hostbuf.nbytes
    cpu = all(d.type & cl.device_type.CPU for d in ctx.devices)
    if not (cpu and nbytes >= HUGE_MIN and hasattr(mmap, "MADV_HUGEPAGE")):
        if hostbuf is None:
            return cl.Buffer(ctx, flags, nbytes)
        return cl.Buffer(ctx, flags | mf.COPY_HOST_PTR, hostbuf=hostbuf)
    # An anonymous map is page aligned and zero-filled; pyopencl keeps `memory` (and so
    # the map) alive as long as the buffer.
    area = mmap.mmap(-1, -(-nbytes // _HUGE) * _HUGE, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    try:
        area.madvise(mmap.MADV_HUGEPAGE)
    except OSError:         # a kernel without transparent huge pages: 4 KiB pages then
        pass
    memory = np.frombuffer(area, dtype=np.uint8, count=nbytes)
    if hostbuf is not None:
        memory[:] = hostbuf.reshape(-1).view(np.uint8)
    return cl.Buffer(ctx, flags | mf.USE_HOST_PTR, hostbuf=memory)
