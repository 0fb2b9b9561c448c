"""The other OpenCL implementations of the devices extra (pip install '.[test]' brings
them) and Debian's PoCL (apt-get install pocl-opencl-icd; .ci/run does): Intel's CPU
runtime and Debian's PoCL give the same bytes as the default device (PyPI's PoCL) for
a compact set of requests, and Oclgrind, a simulator, runs every kernel on the smallest
of them, GPU-shaped work-groups included, with its checks on: any report fails.
The whole per-device suite runs on the default device (conftest.DEVICES)."""
import os
import pathlib
import subprocess
import sys

import pytest
from conftest import CHECKERS, DEVICES

import implementation_cases as cases

HERE = pathlib.Path(__file__).resolve().parent
SMALL = list(cases.SPECS) + list(cases.GROUPS) + ["temporal-scalar", "temporal-vector"]


def _describe(spec):
    from stbn.kernels.device import describe, find_device
    return describe(find_device(spec))


def _debian(spec):
    from stbn.kernels.device import debian_pocl, find_device
    return debian_pocl(find_device(spec))


def _run(device, names, env=None, timeout=600):
    """{case: sha256} from implementation_cases.py on device, and its stderr."""
    r = subprocess.run([sys.executable, str(HERE / "implementation_cases.py"), device, *names],
                       capture_output=True, text=True, timeout=timeout, cwd=HERE,
                       env={**os.environ, **(env or {})})
    assert r.returncode == 0, r.stderr[-3000:]
    return dict(line.split() for line in r.stdout.splitlines()), r.stderr


@pytest.fixture(scope="module")
def reference():
    """The cases' sha256 on the default device (PoCL where the package's wheel is)."""
    return _run(DEFAULT, SMALL + list(cases.LARGE))[0]


DEFAULT = DEVICES[0] if DEVICES else None
SIMULATORS = [d for d in CHECKERS if "Oclgrind" in _describe(d)]


def _params(found, what):
    return found or [pytest.param(None, marks=pytest.mark.skip(f"{what} not installed "
                                                               "(pip install '.[devices]')"))]


DEBIAN = [d for d in CHECKERS if _debian(d)]
NO_DEBIAN = "Debian's PoCL not installed (apt-get install pocl-opencl-icd)"
CPU_RUNTIMES = (_params([d for d in CHECKERS if "Intel(R) OpenCL" in _describe(d)],
                        "Intel's CPU OpenCL runtime")
                + (DEBIAN or [pytest.param(None, marks=pytest.mark.skip(NO_DEBIAN))]))


@pytest.mark.skipif(DEFAULT is None or not DEBIAN, reason=NO_DEBIAN)
def test_debian_pocl_is_a_checker_never_the_default():
    from stbn.kernels.device import debian_pocl, find_device
    assert not debian_pocl(find_device()) and not debian_pocl(find_device("cpu"))
    assert "+debian" not in find_device(DEFAULT).platform.version


@pytest.mark.skipif(DEFAULT is None, reason="no default OpenCL device")
def test_gpu_shaped_cases_match_the_numpy_reference(reference):
    assert _run("numpy", list(cases.GROUPS))[0] == {c: reference[c] for c in cases.GROUPS}


@pytest.mark.skipif(DEFAULT is None, reason="no default OpenCL device")
@pytest.mark.parametrize("device", CPU_RUNTIMES)
@pytest.mark.parametrize("group", list(cases.GROUPS))
def test_cpu_runtime_gpu_shaped(device, group, reference):
    # Before the fix (kernels/void_and_cluster.cl, RESTRICT) reorganise never ended on
    # Intel's runtime.
    got, _ = _run(device, [group], timeout=300)
    assert got[group] == reference[group]


@pytest.mark.slow
@pytest.mark.skipif(DEFAULT is None, reason="no default OpenCL device")
@pytest.mark.parametrize("device", CPU_RUNTIMES)
def test_cpu_runtime_gives_the_same_bytes(device, reference):
    names = [c for c in SMALL if c not in cases.GROUPS] + list(cases.LARGE)
    got, _ = _run(device, names)
    assert got == {k: reference[k] for k in names}, \
        f"{_describe(device)}: {[k for k in got if got[k] != reference[k]]}"


# Oclgrind's checks, as its own command line sets them: the OpenCL API calls, data races
# (global and local memory), and always on, out-of-bounds accesses and barrier divergence.
# Not OCLGRIND_UNINITIALIZED: its plugin stops at LLVM's `freeze` instruction ("Unsupported
# instruction: freeze", Oclgrind 21.10) and reports every later load as uninitialised.
CHECKS = {"OCLGRIND_CHECK_API": "1", "OCLGRIND_DATA_RACES": "1"}
# pyopencl asks each device for CL_DEVICE_COMPUTE_CAPABILITY_MAJOR_NV (0x4000) when it
# makes a kernel; Oclgrind's API check reports that query, not one of the package's.
PROBE = ("Oclgrind - OpenCL runtime error detected\n\tFunction: clGetDeviceInfo\n"
         "\tError:    CL_INVALID_VALUE\n\tFor argument 'param_name'\n")


@pytest.mark.slow
@pytest.mark.skipif(DEFAULT is None, reason="no default OpenCL device")
@pytest.mark.parametrize("device", _params(SIMULATORS, "Oclgrind"))
@pytest.mark.parametrize("case", SMALL + [
    pytest.param("two-cores", marks=pytest.mark.skip(
        "rank_batches: Oclgrind 21.10 cannot make the kernel (llvm.experimental.noalias."
        "scope.decl) and has one compute unit, so the engine never runs it there"))])
def test_oclgrind_reports_nothing(device, case, reference, tmp_path):
    log = tmp_path / "oclgrind.log"
    # pyopencl's CompilerWarning (non-empty build logs) is not Oclgrind's: kept out.
    got, stderr = _run(device, [case], env={**CHECKS, "OCLGRIND_LOG": str(log),
                                            "PYTHONWARNINGS": "ignore:Non-empty compiler output"})
    report = (log.read_text() if log.exists() else "").replace(PROBE, "").strip()
    assert not report and not stderr.replace(PROBE, "").strip(), (report + stderr)[:4000]
    assert got[case] == reference[case]


@pytest.mark.skipif(not CHECKERS, reason="the devices extra is not installed (pip install '.[devices]')")
def test_devices_lists_them_and_device_picks_them_by_name(cli, tmp_path):
    from stbn.kernels.device import checker, find_device, simulated
    listed = cli("devices").stdout
    for name in ("Intel(R) OpenCL", "Oclgrind"):
        assert name in listed
    assert "Intel" in _describe("intel") and "Oclgrind" in _describe("oclgrind")
    assert not checker(find_device()) and not simulated(find_device("cpu"))
    try:                                       # Oclgrind calls itself a GPU too
        assert not simulated(find_device("gpu"))
    except ValueError as e:                    # no GPU here
        assert "device: no OpenCL device matches 'gpu'" in str(e)
    r = cli("generate", "scalar", "--size", "4x4x2", "--format", "npy", "--device", "oclgrind",
            "-o", tmp_path / "m", "-q")
    assert r.returncode == 0, r.stderr
    # A search the user set is left as it is: no Intel runtime where it names none.
    r = cli("devices", env={"OCL_ICD_FILENAMES": str(tmp_path / "none.so")})
    assert r.returncode == 0 and "Intel(R) OpenCL" not in r.stdout
