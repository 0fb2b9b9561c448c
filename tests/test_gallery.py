"""The gallery (/, /gallery/KEY and /gallery/scenes/KEY) and the offline API docs of a real `stbn serve`,
over HTTP and in real headless Chromium (the Debian package, driven by Playwright):
pages load, images render, no console errors, no request leaves 127.0.0.1, and a
screenshot is kept in $STBN_TEST_ARTEFACTS (default test-artefacts/ in the checkout)."""
import hashlib
import json
import os
import pathlib
import re
import shutil

import numpy as np
import OpenImageIO as oiio
import pytest
from conftest import Service, until

from stbn.spec import spec_key

pytestmark = pytest.mark.slow     # every test shares a server that makes masks and a scene first

ARTEFACTS = pathlib.Path(os.environ.get("STBN_TEST_ARTEFACTS",
                                        pathlib.Path(__file__).resolve().parents[1] / "test-artefacts"))
SPECS = [{"kind": "scalar", "size": [16, 16, 4], "format": "png16"},
         {"kind": "unitvec", "dim": 3, "size": [16, 8, 4], "iterations": 20, "format": "npy"},
         {"kind": "white", "size": [12, 12, 2], "format": "exr-half"}]
SCENE = {"tile": [8, 8], "pass": [{"name": "dither", "sampling": "scalar", "depth": 2},
                                  {"name": "shadow", "sampling": "unitvec2", "depth": 2}]}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    svc = Service(tmp_path_factory.mktemp("gallery") / "cache")
    http = svc.http
    try:
        for spec in SPECS:
            assert http.post("/masks", json=spec).status_code in (200, 202)
        scene = http.post("/scenes", json=SCENE)
        assert scene.status_code in (200, 202), scene.text
        http.scene, http.cache = scene.json(), svc.cache
        for key in [spec_key(s) for s in SPECS] + [m["key"] for m in http.scene["members"]]:
            svc.wait(key, timeout=180)
        yield http
    finally:
        svc.stop()


def test_index_and_mask_pages(server, tmp_path):
    page = server.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    for spec in SPECS:
        key = spec_key(spec)
        assert f"/gallery/{key}" in page.text
        detail = server.get(f"/gallery/{key}")
        assert detail.status_code == 200 and f"/masks/{key}/files/mask.json" in detail.text
        thumb = server.get(f"/gallery/{key}/thumb.png")
        assert thumb.status_code == 200 and thumb.headers["content-type"] == "image/png"
        (tmp_path / "t.png").write_bytes(thumb.content)
        inp = oiio.ImageInput.open(str(tmp_path / "t.png"))
        img = inp.read_image("uint8")
        inp.close()
        w, h = spec["size"][:2]
        k = -(-192 // max(w, h))
        assert img.shape[:2] == (h * k, w * k) and np.asarray(img).std() > 0
    assert server.get("/gallery/" + "0" * 64).status_code == 404
    assert server.get("/gallery/nokey/thumb.png").status_code == 404
    assert server.get(f"/gallery/{spec_key(SPECS[0])}/other.png").status_code == 404


def test_scenes_are_listed_with_their_members(server):
    key, members = server.scene["key"], [m["key"] for m in server.scene["members"]]
    page = server.get("/").text
    assert f'href="/gallery/scenes/{key}"' in page and "dither (scalar, spp 1)" in page
    detail = server.get(f"/gallery/scenes/{key}")
    assert detail.status_code == 200 and "shadow" in detail.text and f"/scenes/{key}" in detail.text
    for m in members:
        assert f'href="/gallery/{m}"' in detail.text and f'src="/gallery/{m}/thumb.png"' in detail.text
        assert f'src="/gallery/{m}/thumb.png"' in page
    for bad in ["0" * 64, "..%2Fqueue.sqlite3", key.upper(), key + ".json", "%3Cscript%3E"]:
        r = server.get(f"/gallery/scenes/{bad}")
        assert r.status_code == 404 and r.headers["content-type"] == "application/json", bad


def _hrefs(page):
    return set(re.findall(r'href="([^"]+)"', page))


def test_mask_cards_show_seed_and_format_and_link_each_file(server):
    page = server.get("/").text
    shown = {"png16": "seed 0, png16 (16-bit unorm PNG), slices", "npy": "seed 0, npy (float32 npy)",
             "exr-half": "seed 0, exr-half (half-float EXR), slices"}
    for spec in SPECS:
        key = spec_key(spec)
        card = page.split(f'<a href="/gallery/{key}"><img', 1)[1].split('<div class="card">', 1)[0]
        assert shown[spec["format"]] in card
        files = server.get(f"/masks/{key}").json()["files"]
        assert {f["url"] for f in files} == {h for h in _hrefs(card) if "/files/" in h}
        for f in files:
            r = server.get(f["url"])
            assert r.status_code == 200 and hashlib.sha256(r.content).hexdigest() == f["sha256"]


def test_scene_cards_link_each_texture_and_file(server, cli, tmp_path):
    """The links of a scene's card and page give its textures, shader files and
    scene.json, built on the server from its members: the bytes `stbn scene request`
    writes from the same members."""
    key = server.scene["key"]
    manifest = tmp_path / "s.json"
    manifest.write_text(json.dumps(SCENE))
    r = cli("scene", "request", manifest, "-o", tmp_path / "local", "-q", "--server", str(server.base_url))
    assert r.returncode == 0, r.stderr
    local = sorted(p.name for p in (tmp_path / "local").iterdir())
    card = server.get("/").text.split(f'href="/gallery/scenes/{key}"', 1)[1].split('<div class="card">', 1)[0]
    links = sorted(h for h in _hrefs(card) if "/files/" in h)
    assert links == sorted(f"/scenes/{key}/files/{n}" for n in local)
    assert set(links) <= _hrefs(server.get(f"/gallery/scenes/{key}").text)
    for link in links:
        r = server.get(link)
        assert r.status_code == 200 and r.content == (tmp_path / "local" / link.rsplit("/", 1)[1]).read_bytes(), link
    texture = next(n for n in local if n.endswith(".ktx2"))
    built = server.cache / "builds" / key / texture          # damaged: refused, then built again
    data = bytearray(built.read_bytes())
    data[-1] ^= 1
    built.write_bytes(data)
    r = server.get(f"/scenes/{key}/files/{texture}")
    assert r.status_code == 409 and "failed its sha256 check" in r.json()["detail"]
    assert server.get(f"/scenes/{key}/files/{texture}").content == (tmp_path / "local" / texture).read_bytes()
    for bad in ["..%2Fscene.json", "scene.json.tmp", "mask.npy", "%3Cscript%3E.ktx2", texture.upper()]:
        r = server.get(f"/scenes/{key}/files/{bad}")
        assert r.status_code == 404 and r.headers["content-type"] == "application/json", bad
    assert server.get(f"/scenes/{'0' * 64}/files/scene.json").status_code == 404


def test_scene_files_wait_for_every_member(server):
    """A scene with a member gone: no links on its card, 409 for a file (nothing built),
    until it is posted again and made."""
    other = {**SCENE, "seed": 3}
    body = server.post("/scenes", json=other).json()
    key, member = body["key"], body["members"][0]["key"]
    until(lambda: server.get(f"/scenes/{key}").json()["status"] == "ready", 120, "the scene's masks")
    assert server.delete(f"/masks/{member}").status_code in (200, 204)
    r = server.get(f"/scenes/{key}/files/scene.json")
    assert r.status_code == 409 and "is absent" in r.json()["detail"], r.text
    assert not (server.cache / "builds" / key).exists()
    card = server.get("/").text.split(f'href="/gallery/scenes/{key}"', 1)[1].split('<div class="card">', 1)[0]
    assert "files once every mask is ready (1 not yet)" in card and f"/scenes/{key}/files/" not in card
    assert server.post("/scenes", json=other).status_code in (200, 202)
    until(lambda: server.get(f"/scenes/{key}").json()["status"] == "ready", 120, "the member made again")
    before = server.get("/healthz").json()["cache_bytes"]
    r = server.get(f"/scenes/{key}/files/scene.json")
    assert r.status_code == 200 and r.json()["masks"][0]["key"] == member
    built = sum(p.stat().st_size for p in (server.cache / "builds" / key).iterdir())
    assert server.get("/healthz").json()["cache_bytes"] == before + built     # counted
    assert server.delete(f"/scenes/{key}").status_code == 204
    assert not (server.cache / "builds" / key).exists()                        # and gone with it


def test_docs_need_no_cdn(server):
    r = server.get("/docs")
    assert r.status_code == 200
    assert "http://" not in r.text and "https://" not in r.text
    assert server.get("/redoc").status_code == 404      # ReDoc's bundle fetches a CDN logo
    assert server.get("/static/docs/swagger-ui-bundle.js").status_code == 200
    assert server.get("/static/docs/..%2Fcore.py").status_code == 404
    assert server.get("/static/docs/core.py").status_code == 404


def _chromium():
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        if os.environ.get("CI"):
            pytest.fail("CI needs the Debian package chromium (.ci/run installs it)")
        pytest.skip("no chromium on this machine (apt-get install chromium)")
    return path


@pytest.mark.parametrize("path,ready", [("/", "img"), ("/gallery/{key}", "svg"),
                                        ("/gallery/scenes/{scene}", ".member img"),
                                        ("/docs", ".opblock")])
def test_pages_in_headless_chromium(server, path, ready):
    playwright = pytest.importorskip("playwright.sync_api")
    exe = _chromium()
    base = str(server.base_url).rstrip("/")
    url = base + path.format(key=spec_key(SPECS[1]), scene=server.scene["key"])
    errors, outside = [], []
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, headless=True, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 900})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("requestfailed", lambda r: errors.append(f"failed: {r.url}"))

            def only_local(route):
                if route.request.url.startswith(base):
                    route.continue_()
                else:
                    outside.append(route.request.url)
                    route.abort()
            page.route("**/*", only_local)
            page.goto(url, wait_until="load")
            page.wait_for_selector(ready, timeout=30000)
            broken = page.evaluate("[...document.images].filter(i => !i.complete || !i.naturalWidth)"
                                   ".map(i => i.src)")
            ARTEFACTS.mkdir(parents=True, exist_ok=True)
            name = (path.strip("/").replace("/", "_").replace("{key}", "mask")
                    .replace("{scene}", "scene") or "index")
            page.screenshot(path=str(ARTEFACTS / f"gallery-{name}.png"), full_page=True)
        finally:
            browser.close()
    assert broken == [] and errors == [] and outside == [], (broken, errors, outside)
