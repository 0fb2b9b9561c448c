"""POST /scenes and `stbn scene request` against a real `stbn serve` on 127.0.0.1."""
import json
import re

import pytest

from conftest import request_and_build_agree

from stbn import scene
from test_service import Service, cli

MANIFEST = {"tile": [12, 10], "pass": [
    {"name": "dither", "sampling": "scalar", "depth": 4},
    {"name": "shadow", "sampling": "unitvec2", "depth": 4, "spp": 2},
    {"name": "alpha", "sampling": "scalar", "depth": 4, "bits": 4},     # dither's mask again
]}


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    s = Service(tmp_path_factory.mktemp("scenes") / "cache", "--workers", "2")
    yield s
    s.stop()


@pytest.mark.slow
def test_post_scenes_answers_with_the_plan_and_member_keys(svc):
    r = svc.http.post("/scenes", json=MANIFEST)
    assert r.status_code in (200, 202), r.text
    body = r.json()
    plan = scene.plan(scene.parse(MANIFEST))
    assert body["plan"] == json.loads(json.dumps(plan))
    assert [m["key"] for m in body["members"]] == [m["key"] for m in plan["members"]]
    assert len(body["members"]) == 3                      # dither/alpha share one mask
    for m in body["members"]:
        ready = svc.wait(m["key"])
        assert [f["name"] for f in ready["files"]] == ["mask.npy", "mask.json"]
    again = svc.http.post("/scenes", json=MANIFEST)
    assert again.status_code == 200 and again.json()["status"] == "ready"


@pytest.mark.slow
def test_members_are_shared_with_plain_requests_and_other_scenes(svc):
    plan = scene.plan(scene.parse(MANIFEST))
    first = plan["members"][0]
    r = svc.http.post("/scenes", json=MANIFEST)
    assert r.status_code in (200, 202)
    svc.wait(first["key"])
    plain = svc.http.post("/masks", json=first["spec"])
    assert plain.json()["key"] == first["key"] and plain.status_code == 200
    other = {"tile": [12, 10], "layout": "dds",
             "pass": [{"name": "grain", "sampling": "scalar", "depth": 4, "bits": 8}]}
    r = svc.http.post("/scenes", json=other)
    assert r.status_code == 200 and r.json()["members"][0]["key"] == first["key"]
    assert svc.generations(first["key"]) == 1


@pytest.mark.slow
def test_request_writes_the_same_files_as_a_local_build(svc, tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text('tile = [12, 10]\n'
                    '[[pass]]\nname = "dither"\nsampling = "scalar"\ndepth = 4\n'
                    '[[pass]]\nname = "shadow"\nsampling = "unitvec2"\ndepth = 4\nspp = 2\n'
                    '[[pass]]\nname = "alpha"\nsampling = "scalar"\ndepth = 4\nbits = 4\n')
    request_and_build_agree(cli, path, tmp_path, svc.url)


def test_a_posted_scene_is_recorded_once_and_listed(svc):
    first = svc.http.post("/scenes", json=MANIFEST).json()
    again = svc.http.post("/scenes", json=json.loads(json.dumps(MANIFEST)))   # same plan
    key = first["key"]
    assert again.json()["key"] == key and first["url"] == f"/scenes/{key}"
    assert [p.name for p in (svc.cache / "scenes").iterdir()].count(f"{key}.json") == 1
    assert not [p for p in (svc.cache / "scenes").iterdir() if p.name.startswith(".")]
    listed = svc.http.get("/scenes").json()
    assert [i["key"] for i in listed["items"]].count(key) == 1
    item = next(i for i in listed["items"] if i["key"] == key)
    assert item["passes"] == ["dither", "shadow", "alpha"] and len(item["members"]) == 3
    for m in first["members"]:
        svc.wait(m["key"])
    got = svc.http.get(f"/scenes/{key}")
    assert got.status_code == 200 and got.json()["status"] == "ready"
    assert got.json()["plan"] == first["plan"]
    assert [(m["key"], m["status"]) for m in got.json()["members"]] == [
        (m["key"], "ready") for m in first["members"]]
    other = svc.http.post("/scenes", json={**MANIFEST, "seed": 7}).json()
    assert other["key"] != key and svc.http.get("/scenes").json()["items"][0]["key"] == other["key"]


@pytest.mark.parametrize("path", ["/scenes/" + "0" * 64, "/scenes/..%2Fqueue.sqlite3",
                                  "/scenes/" + "A" * 64, "/scenes/%2e%2e", "/scenes/x.json"])
def test_unknown_or_hostile_scene_keys_are_404(svc, path):
    r = svc.http.get(path)         # an encoded "/" leaves the route: FastAPI's own 404
    detail = r.json()["detail"]
    assert r.status_code == 404 and (detail == "Not Found" or detail.startswith("key: no scene")), r.text


@pytest.mark.parametrize("body,status,line", [
    (b'{"pass": []}', 422, "pass: must be a list of 1 to 64"),
    (b'{"pass": [{"name": "a", "sampling": "scalar", "bogus": 1}]}', 422, "pass a: bogus: unknown field"),
    (b'{"pass": [{"name": "a", "sampling": "scalar"}, {"name": "a", "sampling": "scalar"}]}', 422,
     "pass a: name: used by an earlier pass"),
    (b'{"tile": [99999, 2], "pass": [{"name": "a", "sampling": "scalar"}]}', 422, "tile: must be an integer"),
    (b'{"pass": [{"name": "a\\u0000", "sampling": "scalar"}]}', 422, "pass 1: name: required"),
    (b'{"pass": [{"name": "a", "sampling": "scalar", "spp": 1e400}]}', 422, "pass a: spp: must be an integer"),
    (b'[' * 5000, 422, "manifest: not valid JSON"),
    (b'\x00{}', 422, "manifest: contains a NUL byte"),
    (b'{"tile": [1024, 1024], "pass": [{"name": "ao", "sampling": "cosine", "filter_xy": "gauss:1.3435", '
     b'"filter_z": "ema:0.1"}]}', 422, "pass ao: tile: a cosine mask of 1024x1024x32 would take about"),
    (b'{"tile": [2048, 2048], "pass": [{"name": "a", "sampling": "scalar", "depth": 2}]}', 413,
     "pass a: size: W*H*D must be at most"),
    (b'{"pass": [' + b'{"name": "a", "sampling": "scalar"},' * 1000 + b'{}]}', 413, "body: must be at most"),
])
def test_bad_scenes_are_refused_with_one_line(svc, body, status, line):
    before = svc.http.get("/masks").json()["total"], svc.http.get("/scenes").json()["total"]
    r = svc.http.post("/scenes", content=body, headers={"content-type": "application/json"})
    assert r.status_code == status, r.text
    assert line in r.json()["detail"] and "\n" not in r.json()["detail"]
    after = svc.http.get("/masks").json()["total"], svc.http.get("/scenes").json()["total"]
    assert after == before                                 # nothing queued or recorded


@pytest.mark.parametrize("alpha", ["ema:1e-17", "ema:5e-324", "ema:1e-300"])
def test_a_tiny_ema_pass_is_planned_and_built(svc, alpha):
    # 500 (ZeroDivisionError in the depth rule) before.
    manifest = {"tile": [8, 8], "max_depth": 4,
                "pass": [{"name": "d", "sampling": "scalar", "filter_z": alpha}]}
    r = svc.http.post("/scenes", json=manifest)
    assert r.status_code in (200, 202), r.text
    (member,) = r.json()["members"]
    assert r.json()["plan"]["members"][0]["spec"]["size"] == [8, 8, 4]
    assert svc.wait(member["key"])["status"] == "ready"


def test_request_of_a_bad_manifest_exits_2_before_any_io(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[[pass]]\nname = "a"\nsampling = "scalar"\nspp = 0\n')
    r = cli("scene", "request", str(path), "-o", str(tmp_path / "out"), "--server", "http://127.0.0.1:9")
    assert r.returncode == 2 and r.stderr.strip() == "stbn: error: pass a: spp: must be an integer in [1, 16], got 0"
    assert not (tmp_path / "out").exists()


def test_request_without_a_server_exits_3(tmp_path):
    path = tmp_path / "ok.toml"
    path.write_text('[[pass]]\nname = "a"\nsampling = "scalar"\n')
    r = cli("scene", "request", str(path), "-o", str(tmp_path / "out"), "--server", "http://127.0.0.1:9")
    assert r.returncode == 3 and "cannot reach" in r.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_post_scenes_needs_a_token_where_the_server_has_them(tmp_path):
    s = Service(tmp_path / "cache", env={"STBN_TOKENS": "s3cret"})
    try:
        s.hold_workers()                   # the members stay queued
        assert s.http.post("/scenes", json=MANIFEST).status_code == 401
        assert s.http.post("/scenes", json=MANIFEST, headers={"Authorization": "Bearer no"}).status_code == 403
        r = s.http.post("/scenes", json=MANIFEST, headers={"Authorization": "Bearer s3cret"})
        assert r.status_code == 202 and r.json()["status"] == "waiting"
        assert {m["status"] for m in r.json()["members"]} == {"queued"}
        schema = s.http.get("/openapi.json").json()["paths"]["/scenes"]["post"]
        props = schema["requestBody"]["content"]["application/json"]["schema"]["properties"]
        assert set(props) == {n for n, _, _ in scene.TOP_FIELDS}
    finally:
        s.stop()


@pytest.mark.slow
def test_a_filtered_scene_builds_through_the_service(svc, tmp_path):
    """A filtered member is made on the server by the filter-adapted engine."""
    path = tmp_path / "taa.toml"
    path.write_text('tile = [4, 4]\n[[pass]]\nname = "taa"\nsampling = "scalar"\nfilter_z = "ema:0.5"\n')
    r = cli("scene", "request", str(path), "-o", str(tmp_path / "out"), "--server", svc.url, "-q",
            "--timeout", "60")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "out" / "scene.json").read_text())["passes"][0]["layers"] == 8
    scene_line, mask_line = r.stdout.splitlines()         # each key labelled with what it is
    assert re.fullmatch(r"scene [0-9a-f]{64}", scene_line)
    assert re.fullmatch(r"mask  [0-9a-f]{64}  taa", mask_line)


@pytest.mark.slow
def test_4d_and_stratified_passes_through_the_service(svc, tmp_path):
    """spp_axis = "w" (one 4-D member) and time = "stratified" reach the service's
    schema and engines; `scene request` writes the bytes of a local build."""
    path = tmp_path / "scene.toml"
    path.write_text('tile = [8, 8]\n'
                    '[[pass]]\nname = "grain"\nsampling = "scalar"\nspp = 2\nspp_axis = "w"\n'
                    'axes = "2x2"\nsigma_w = 1.5\ndepth = 4\n'
                    '[[pass]]\nname = "dither"\nsampling = "scalar"\ntime = "stratified"\ndepth = 4\n')
    raw = scene.load(path)
    r = svc.http.post("/scenes", json=raw)
    assert r.status_code in (200, 202), r.text
    sizes = [m["spec"]["size"] for m in r.json()["plan"]["members"]]
    assert sizes == [[8, 8, 4, 2], [8, 8, 4]]
    bad = svc.http.post("/scenes", json={"pass": [{"name": "g", "sampling": "scalar", "spp_axis": "w"}]})
    assert bad.status_code == 422 and "spp_axis: w makes sample s the W index s" in bad.text
    request_and_build_agree(cli, path, tmp_path, svc.url)
    grain = json.loads((tmp_path / "local" / "scene.json").read_text())["passes"][0]
    assert grain["layers"] == 8 and [s["first_layer"] for s in grain["samples"]] == [0, 4]
