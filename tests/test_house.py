"""House rules that code review keeps missing: no dead names, no pointers outside the
repository, one table of random streams, kernel layouts that come from the host."""
import ast
import pathlib

import numpy as np
import pyopencl as cl
import pytest

from stbn import rng
from stbn.kernels import device as devices
from stbn.kernels import void_and_cluster
from stbn.kernels.void_and_cluster_reference import void_and_cluster_ranks as reference_ranks

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _unread_names(path):
    """Local names that a function assigns and never reads (not `_`-prefixed)."""
    tree = ast.parse(path.read_text())
    found = []
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            names = [n for n in ast.walk(fn) if isinstance(n, ast.Name)]
            read = {n.id for n in names if not isinstance(n.ctx, ast.Store)}
            shared = {x for n in ast.walk(fn) if isinstance(n, (ast.Global, ast.Nonlocal)) for x in n.names}
            found += [f"{path.relative_to(ROOT)}:{n.lineno} {n.id}" for n in names
                      if isinstance(n.ctx, ast.Store) and n.id not in read | shared
                      and not n.id.startswith("_")]
    return found


def test_no_local_name_is_assigned_and_never_read():
    files = [p for d in ("src/stbn", "kernels", "client") for p in sorted((ROOT / d).glob("*.py"))]
    assert files
    assert [name for p in files for name in _unread_names(p)] == []


def test_no_project_file_points_outside_the_repository():
    # Background notes of the developers are not part of the project: say it here.
    hits = []
    for path in ROOT.rglob("*"):
        rel = path.relative_to(ROOT)
        if rel.parts[0].startswith(".") or not path.is_file() or "__pycache__" in rel.parts:
            continue
        try:
            text = path.read_text()
        except (UnicodeDecodeError, OSError):
            continue
        hits += [f"{rel}: {word}" for word in ("REFERENCE.md", "shared/") if word in text
                 and rel != pathlib.Path("tests/test_house.py")]
    assert hits == []


def test_random_streams_never_overlap():
    for table in (rng.MASK_STREAMS, rng.ANALYSIS_STREAMS):
        spans = sorted(table.values())
        for (first, count), (after, _) in zip(spans, spans[1:]):
            assert first + count <= after, table
    assert rng.MAX_COUNT > 10**7 and rng.MAX_COUNT > (1 << 14)    # steps, frames
    # stream_key is random_bits' key: the device's swap steps use it directly.
    bits = rng.random_bits(5, 9, 3)
    key = np.uint64(rng.stream_key(5, 9))
    assert bits[2] == rng.splitmix64(np.uint64(2 * rng.COUNTER_STEP % 2**64) + key)


def test_kernel_layout_comes_from_the_host(monkeypatch):
    # A plan with room for more tree levels moves every header field behind the counts;
    # the kernels follow because the host passes the layout with -D.
    monkeypatch.setattr(void_and_cluster, "MAX_LEVELS", 9)
    for size in ((4, 3, 1), (13, 7, 3)):      # no tree (a kernel that reads the wrong
        got, _ = void_and_cluster.void_and_cluster_ranks(size, seed=1)   # taps fails fast)
        np.testing.assert_array_equal(got, reference_ranks(size, seed=1))   # and 2 levels


@pytest.mark.parametrize("name", ["void_and_cluster", "swap_optimizer"])
def test_kernels_refuse_to_build_without_the_hosts_constants(name):
    ctx, _ = devices.context_for(devices.find_device())
    with pytest.raises(cl.RuntimeError):
        devices.program(ctx, name, ())


def _package_modules():
    """Every module file of the package and the one name it is imported as."""
    import os
    base = ROOT / "src"
    files = sorted(pathlib.Path(d, f) for d, _, names in os.walk(base, followlinks=True)
                   for f in names if f.endswith(".py"))
    return {".".join(p.relative_to(base).with_suffix("").parts).removesuffix(".__init__"): p
            for p in files}


def test_every_module_has_one_name_under_src():
    import importlib.util
    import stbn
    modules = _package_modules()
    # The three top-level folders are in the package, through src/stbn's links.
    assert {"stbn.kernels.void_and_cluster", "stbn.service.api", "stbn.client.cli"} <= set(modules)
    if pathlib.Path(stbn.__file__).resolve().is_relative_to(ROOT / "src"):    # an editable install
        for name, path in modules.items():
            assert pathlib.Path(importlib.util.find_spec(name).origin).resolve() == path.resolve()


@pytest.mark.parametrize("folder", ["kernels", "service", "client"])
def test_a_top_level_folder_cannot_be_imported_under_a_second_name(folder):
    import subprocess
    import sys
    run = subprocess.run([sys.executable, "-c", f"import {folder}"], cwd=ROOT,
                         capture_output=True, text=True)
    assert run.returncode == 1 and f"import this folder as stbn.{folder}" in run.stderr


@pytest.mark.slow
def test_mypy_finds_every_module_of_the_package(tmp_path):
    import subprocess
    import sys
    mypy = pytest.importorskip("mypy")
    assert mypy
    run = subprocess.run([sys.executable, "-m", "mypy", "--cache-dir", str(tmp_path),
                          "--follow-imports=silent", "src/stbn"],
                         cwd=ROOT, capture_output=True, text=True)
    # Type errors are not this test's business; finding the modules is.
    assert not [line for line in run.stdout.splitlines()
                if "import-not-found" in line or "Cannot find" in line], run.stdout
    assert f"{len(_package_modules())} source files" in run.stdout, run.stdout


def _imports_of(path):
    """Names of the stbn modules a file imports, at any depth (lazy imports too)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("stbn"):
            found |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("stbn")}
    return found


def test_no_module_imports_its_importer():
    """No import cycle, lazy imports included: e.g. cli registers the other command
    modules, which share client/common.py instead of importing cli back; the kinds
    registry names its engines by module path and imports them only to run them."""
    modules = _package_modules()
    graph = {n: _imports_of(p) & set(modules) - {n} for n, p in modules.items()}

    def reach(start):
        seen, todo = set(), [start]
        while todo:
            for m in graph[todo.pop()] - seen:
                seen.add(m)
                todo.append(m)
        return seen

    assert [n for n in graph if n in reach(n)] == []
