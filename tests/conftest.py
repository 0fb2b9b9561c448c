"""Shared test helpers: the CLI as a subprocess, EXR images, and one test per OpenCL
device (as pyopencl's own tests do), so that every device present is checked."""
import os
import subprocess
import sys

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
    try:
        from stbn.kernels.device import list_devices
        return [index for index, _ in list_devices()]
    except Exception:        # no OpenCL at all: the device tests are reported as skipped
        return []


DEVICES = _device_ids()


@pytest.fixture(params=DEVICES or [pytest.param(None, marks=pytest.mark.skip("no OpenCL device"))])
def device(request):
    """Each OpenCL device present, as a 'P:D' spec that --device accepts."""
    return request.param
