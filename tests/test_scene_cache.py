"""`stbn scene build` keeps its members in a local cache (stbn.service.cache's entries,
keyed by spec_key): a rebuild whose layout alone changed makes no mask and writes the
same bytes; a damaged entry is found by its sha256 and made again."""
import json
import os
import re
import time

import pytest

from stbn import scene
from stbn.client import cli
from stbn.service.config import default_cache_dir

MANIFEST = {"tile": [8, 8], "pass": [{"name": "grain", "sampling": "scalar", "depth": 2},
                                     {"name": "shadow", "sampling": "unitvec2", "depth": 2}]}
# The same masks, laid out otherwise: another layout, a pass renamed.
RELAID = {**MANIFEST, "layout": "stack-png",
          "pass": [{**MANIFEST["pass"][0], "name": "dots"}, MANIFEST["pass"][1]]}


def build(tmp_path, capsys, manifest, out, *flags):
    path = tmp_path / f"{out}.json"
    path.write_text(json.dumps(manifest))
    code = cli.main(["scene", "build", str(path), "-o", str(tmp_path / out), *flags])
    err = capsys.readouterr().err
    assert code == 0, err
    made, reused = map(int, re.search(r"masks: (\d+) made, (\d+) from the cache", err).groups())
    return made, reused, err


def files_of(folder):
    return {p.name: p.read_bytes() for p in folder.iterdir()}


def entries(cache):
    return sorted(p.name for p in (cache / "entries").iterdir())


def test_a_rebuild_with_only_the_layout_changed_makes_no_mask(tmp_path, capsys, own_member_cache):
    assert build(tmp_path, capsys, MANIFEST, "first")[:2] == (2, 0)
    keys = sorted(m["key"] for m in scene.plan(scene.parse(MANIFEST))["members"])
    assert entries(own_member_cache) == keys
    t0 = time.perf_counter()
    made, reused, err = build(tmp_path, capsys, RELAID, "relaid")
    assert (made, reused) == (0, 2) and "mask 1/2 for dots: from the cache" in err
    assert time.perf_counter() - t0 < 5
    assert build(tmp_path, capsys, RELAID, "fresh", "--no-cache")[:2] == (2, 0)
    assert files_of(tmp_path / "relaid") == files_of(tmp_path / "fresh")
    assert entries(own_member_cache) == keys        # --no-cache neither read nor wrote it


@pytest.mark.parametrize("damage", ["flip a byte", "truncate", "delete", "bad record", "other spec"])
def test_a_damaged_entry_is_made_again(tmp_path, capsys, own_member_cache, damage):
    build(tmp_path, capsys, MANIFEST, "first")
    key = scene.plan(scene.parse(MANIFEST))["members"][0]["key"]
    entry = own_member_cache / "entries" / key
    npy, record = entry / "mask.npy", entry / "mask.json"
    if damage == "flip a byte":
        data = bytearray(npy.read_bytes())
        data[-1] ^= 1
        npy.write_bytes(data)
    elif damage == "truncate":
        npy.write_bytes(npy.read_bytes()[:-4])
    elif damage == "delete":
        npy.unlink()
    elif damage == "bad record":
        record.write_text("{")
    else:                       # a record whose spec is not this key's
        r = json.loads(record.read_text())
        record.write_text(json.dumps({**r, "spec": {**r["spec"], "seed": 7}}))
    made, reused, err = build(tmp_path, capsys, MANIFEST, "again")
    assert (made, reused) == (1, 1) and f"cached mask {key[:12]} failed its check" in err
    assert files_of(tmp_path / "again") == files_of(tmp_path / "first")
    assert build(tmp_path, capsys, MANIFEST, "third")[:2] == (0, 2)    # whole again


def test_entries_honour_the_umask(tmp_path, capsys, own_member_cache):
    old = os.umask(0o007)
    try:
        build(tmp_path, capsys, {**MANIFEST, "pass": MANIFEST["pass"][:1]}, "out", "--cache",
              str(tmp_path / "c"))
    finally:
        os.umask(old)
    (entry,) = (tmp_path / "c" / "entries").iterdir()
    assert entry.stat().st_mode & 0o777 == 0o770
    assert {p.stat().st_mode & 0o777 for p in entry.iterdir()} == {0o660}
    assert list(own_member_cache.iterdir()) == []      # --cache DIR, not $STBN_CACHE_DIR


def test_least_recently_used_masks_go_beyond_the_bound(tmp_path, capsys, own_member_cache):
    build(tmp_path, capsys, MANIFEST, "a")
    old = entries(own_member_cache)
    stale = own_member_cache / "entries" / f".{old[0]}.abandoned"   # a killed build's staging
    stale.mkdir()
    os.utime(stale, (time.time() - 7200,) * 2)
    other = {**MANIFEST, "seed": 5}
    build(tmp_path, capsys, other, "b", "--cache-max-bytes", "0")
    now = entries(own_member_cache)
    assert now == sorted(m["key"] for m in scene.plan(scene.parse(other))["members"])
    assert not set(now) & set(old) and not stale.exists()       # this build's stay, even over 0
    build(tmp_path, capsys, MANIFEST, "c", "--cache-max-bytes", "1G")
    assert len(entries(own_member_cache)) == 4


@pytest.mark.parametrize("flags,env,line", [
    (["--cache", ""], {}, "--cache: must name a folder, got ''"),
    (["--cache", "{file}"], {}, "--cache: cannot keep masks in {file}: "),
    (["--cache", "{file}/sub"], {}, "--cache: cannot keep masks in {file}/sub: "),
    (["--cache", "/proc/stbn-cache"], {}, "--cache: cannot keep masks in /proc/stbn-cache: "),
    (["--cache", "x" * 5000], {}, "--cache: cannot keep masks in "),
    ([], {"STBN_CACHE_DIR": "{file}"}, "STBN_CACHE_DIR: cannot keep masks in {file}: "),
    ([], {"STBN_CACHE_DIR": "", "XDG_CACHE_HOME": "{file}"},
     "the user cache folder: cannot keep masks in {file}/stbn/masks: "),
    (["--cache", "c", "--no-cache"], {}, "argument --no-cache: not allowed with argument --cache"),
    (["--cache-max-bytes", "-1"], {}, "--cache-max-bytes: must be bytes"),
    (["--cache-max-bytes", "1X"], {}, "--cache-max-bytes: must be bytes"),
    (["--cache-max-bytes", "nan"], {}, "--cache-max-bytes: must be bytes"),
    (["--cache-max-bytes", ""], {}, "--cache-max-bytes: must be bytes"),
    (["--cache-max-bytes", "9" * 30], {}, "--cache-max-bytes: must be bytes"),
])
def test_bad_cache_settings(tmp_path, capsys, monkeypatch, flags, env, line):
    file = tmp_path / "a-file"
    file.write_text("not a folder")
    for name, value in env.items():
        monkeypatch.setenv(name, value.format(file=file))
    path = tmp_path / "s.json"
    path.write_text(json.dumps(MANIFEST))
    code = cli.main(["scene", "build", str(path), "-o", str(tmp_path / "out"),
                     *[f.format(file=file) for f in flags]])
    err = capsys.readouterr().err.splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("stbn: error: " + line.format(file=file)), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file", "s.json"]


def test_the_default_folder(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir("masks") == tmp_path / "xdg" / "stbn" / "masks"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/path")       # ignored, as XDG says
    assert default_cache_dir("masks") == tmp_path / ".cache" / "stbn" / "masks"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert default_cache_dir() == tmp_path / ".cache" / "stbn" / "service"
