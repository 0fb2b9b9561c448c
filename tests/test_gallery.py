"""The gallery (/, /gallery/KEY and /gallery/scenes/KEY) and the offline API docs of a real `stbn serve`,
over HTTP and in real headless Chromium (the Debian package, driven by Playwright):
pages load, images render, no console errors, no request leaves 127.0.0.1, and a
screenshot is kept in $STBN_TEST_ARTEFACTS (default test-artefacts/ in the checkout)."""
import os
import pathlib
import shutil

import numpy as np
import OpenImageIO as oiio
import pytest
from conftest import Service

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
        http.scene = scene.json()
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
