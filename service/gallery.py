"""The gallery at / of `stbn serve`: every ready mask in the cache with its thumbnail,
spectrum, figures, temporal error curve and file links, and a page per mask; every
recorded scene with its passes and members, and a page per scene; and the
API docs at /docs served from local files (fastapi-offline's copy of Swagger UI), so
nothing is fetched from a CDN (create_app turns FastAPI's own /docs and /redoc off;
ReDoc stays off: its bundle loads its logo from a CDN).

Images are made on request from the entry's files after their sha256 check, as PNG
bytes in memory (a small zlib PNG writer: no plotting library in the service), and
kept in a small LRU by (key, record sha256). Plots are inline SVG.
"""
import functools
import html
import json
import pathlib
import struct
import zlib
from urllib.parse import quote

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, Response

from stbn.service.cache import KEY_RE, Corrupt
from stbn.service.deps import Context, context
from stbn.service.scenes_api import lookup_scene, member_status, scene_files

INDEX_LIMIT = 500        # cards on the index page (newest first)
ASSETS = ("swagger-ui-bundle.js", "swagger-ui.css", "favicon.png")
THUMB_MIN = 192          # thumbnails are scaled up (nearest) to at least this many px
STYLE = """body{font:14px system-ui,sans-serif;margin:1.5em;background:#fafafa;color:#222}
table{border-collapse:collapse}td,th{padding:4px 8px;border-bottom:1px solid #ddd;text-align:left}
img{image-rendering:pixelated;border:1px solid #ccc;background:#fff}
.grid{display:flex;flex-wrap:wrap;gap:1em}.card{background:#fff;padding:.6em;border:1px solid #ddd}
code{font-size:12px}"""


def png_bytes(image):
    """8-bit grey (H, W) or RGB (H, W, 3) array in [0, 1] as PNG bytes."""
    a = np.clip(np.nan_to_num(np.asarray(image, dtype=np.float64)) * 255 + 0.5, 0, 255).astype(np.uint8)
    h, w = a.shape[:2]
    colour = 2 if a.ndim == 3 else 0
    rows = a.reshape(h, -1)
    raw = b"".join(b"\x00" + rows[y].tobytes() for y in range(h))

    def chunk(tag, data):
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def _upscale(img):
    h, w = img.shape[:2]
    k = max(1, -(-THUMB_MIN // max(1, max(h, w))))
    return np.repeat(np.repeat(img, k, axis=0), k, axis=1)


def _normalise(a):
    lo, hi = np.nanmin(a), np.nanmax(a)
    return (a - lo) / (hi - lo) if hi > lo else np.zeros_like(a)


def images_of(mask):
    """{"thumb": frame 0, "spectrum": log XY power (mean of frames)} as PNG bytes;
    vector masks show their first three components as RGB."""
    from stbn.plots import log_spectrum          # NumPy only
    v = np.asarray(mask, dtype=np.float64)
    if v.ndim == 3:
        frame, scalar = _normalise(v[0]), v
    else:
        comps = v[0, ..., :3]
        frame = np.stack([_normalise(comps[..., c]) for c in range(comps.shape[-1])] +
                         [np.zeros(comps.shape[:2])] * (3 - comps.shape[-1]), axis=-1)
        scalar = v[..., 0]
    return {"thumb": png_bytes(_upscale(frame)),
            "spectrum": png_bytes(_upscale(_normalise(log_spectrum(scalar))))}


def _svg_curve(curve, width=420, height=180):
    """An inline SVG of an error curve against frames (log y)."""
    ys = [y for y in curve if y]
    if len(ys) < 2:
        return "<p>no temporal error curve</p>"
    lo, hi = np.log10(min(ys)), np.log10(max(ys))
    span = hi - lo or 1.0
    pts = " ".join(f"{30 + i * (width - 40) / (len(curve) - 1):.1f},"
                   f"{10 + (hi - np.log10(y)) / span * (height - 30):.1f}"
                   for i, y in enumerate(curve) if y)
    return (f'<svg width="{width}" height="{height}" role="img" aria-label="temporal error">'
            f'<rect width="100%" height="100%" fill="#fff"/>'
            f'<polyline fill="none" stroke="#c33" stroke-width="2" points="{pts}"/>'
            f'<text x="2" y="14" font-size="11">{max(ys):.2e}</text>'
            f'<text x="2" y="{height - 18}" font-size="11">{min(ys):.2e}</text>'
            f'<text x="{width / 2 - 20}" y="{height - 4}" font-size="11">frame</text></svg>')


def _figure(value):
    return "n/a" if value is None else f"{value:.3e}"


def _page(title, body):
    return HTMLResponse(f'<!doctype html><html lang="en"><head><meta charset="utf-8">'
                        f'<title>{html.escape(title)}</title><link rel="icon" href="/static/docs/favicon.png">'
                        f'<style>{STYLE}</style></head><body>{body}</body></html>')


def _label(spec):
    size = "x".join(str(s) for s in spec.get("size", []))
    return f"{spec.get('kind', '?')} {size}"


router = APIRouter(include_in_schema=False)
STATIC = pathlib.Path(__import__("fastapi_offline").__file__).parent / "static"


def _ready(ctx, key):
    row = ctx.store.get(key) if KEY_RE.fullmatch(key) else None
    if row is None or row["status"] != "ready":
        raise HTTPException(404, f"key: no ready mask {key} on this server")
    try:
        return row, ctx.cache.record(key, row["record_sha256"])
    except Corrupt as e:
        raise HTTPException(404, f"key: {e}") from None


@functools.lru_cache(maxsize=128)
def _images(cache, key, record_sha256):
    from stbn.masks import load_mask
    from stbn.kinds import KINDS
    record = cache.record(key, record_sha256)
    for f in record["files"]:                 # only checked bytes are shown
        cache.open_file(key, f["name"], f["sha256"]).close()
    mask = load_mask(cache.entry(key))
    return images_of(KINDS[record["spec"]["kind"]].decode(record["spec"], mask))


@router.get("/static/docs/{name}")
def asset(name: str):
    if name not in ASSETS:
        raise HTTPException(404, f"name: no asset {name!r}")
    return FileResponse(STATIC / name, headers={"Cache-Control": "public, max-age=86400"})


@router.get("/docs")
def docs(request: Request):
    app = request.app
    return get_swagger_ui_html(openapi_url=app.openapi_url, title=f"{app.title} - docs",
                               swagger_js_url="/static/docs/swagger-ui-bundle.js",
                               swagger_css_url="/static/docs/swagger-ui.css",
                               swagger_favicon_url="/static/docs/favicon.png")


@router.get("/")
def index(ctx: Context = Depends(context)):
    total, rows = ctx.store.list(0, INDEX_LIMIT, "ready")
    cards = []
    for row in rows:
        spec, key = json.loads(row["spec"]), row["key"]
        cards.append(f'<div class="card"><a href="/gallery/{key}"><img src="/gallery/{key}/thumb.png" '
                     f'width="{THUMB_MIN}" alt="frame 0 of {html.escape(_label(spec))}"></a><br>'
                     f'<a href="/gallery/{key}">{html.escape(_label(spec))}</a><br>'
                     f'<code>{key[:16]}</code><br>{html.escape(_stored(spec))}'
                     f'{_file_links(ctx, row)}</div>')
    shown = f" (the newest {len(rows)} shown)" if total > len(rows) else ""
    scenes = ctx.cache.scene_keys()
    scene_cards = []
    for key in scenes[:INDEX_LIMIT]:
        plan = ctx.cache.scene(key)
        if plan is not None:
            scene_cards.append(f'<div class="card"><a href="/gallery/scenes/{key}">scene '
                               f'<code>{key[:16]}</code></a><br>{_passes_line(plan)}'
                               f'{_members(ctx, plan, THUMB_MIN // 2)}{_scene_links(ctx, key, plan)}</div>')
    body = (f"<h1>stbn masks</h1><p>{total} ready mask(s) in this cache{shown}. "
            f'API: <a href="/docs">/docs</a>, <a href="/masks">/masks</a>, '
            f'<a href="/scenes">/scenes</a>.</p>'
            f'<div class="grid">{"".join(cards)}</div>'
            f'<h2 id="scenes">Scenes</h2><p>{len(scenes)} scene(s) recorded.</p>'
            f'<div class="grid">{"".join(scene_cards)}</div>')
    return _page("stbn masks", body)


FORMATS = {"png8": "8-bit unorm PNG", "png16": "16-bit unorm PNG", "tiff16": "16-bit unorm TIFF",
           "exr-half": "half-float EXR", "exr-float": "32-bit float EXR", "npy": "float32 npy"}
CARD_FILES = 6           # more files than this on a card fold into a <details>


def _stored(spec):
    """Seed and file format of a mask, as its card says them."""
    fmt = str(spec.get("format"))
    layout = "" if fmt == "npy" else f", {spec.get('layout')}"
    return f"seed {spec.get('seed')}, {fmt} ({FORMATS.get(fmt, 'unknown format')}){layout}"


def _links(pairs):
    """(href, text) pairs as links, folded into a <details> beyond CARD_FILES."""
    links = " ".join(f'<a href="{html.escape(href)}">{html.escape(text)}</a>' for href, text in pairs)
    if len(pairs) > CARD_FILES:
        return f'<details><summary>{len(pairs)} files</summary>{links}</details>'
    return f"<div>{links}</div>"


def _file_links(ctx, row):
    """Links to each file of a ready mask: its mask.json is checked, the files are
    checked when they are served."""
    key = row["key"]
    try:
        record = ctx.cache.record(key, row["record_sha256"], files=False)
    except (Corrupt, OSError, ValueError):
        return "<div>files: the record does not check out</div>"
    names = [f["name"] for f in record["files"]] + ["mask.json"]
    return _links([(f"/masks/{key}/files/{quote(n)}", n) for n in names])


def _scene_links(ctx, key, plan):
    """Links to each texture file, shader file and scene.json of a scene (built from
    its members on first download), or why there are none yet."""
    waiting = [m for m in plan["members"] if member_status(ctx, m["key"]) != "ready"]
    if waiting:
        return f"<div>files once every mask is ready ({len(waiting)} not yet)</div>"
    return _links([(f"/scenes/{key}/files/{quote(n)}", n) for _, n in scene_files(plan)])


def _passes_line(plan):
    return ", ".join(html.escape(f"{p['name']} ({p['sampling']}, spp {p['spp']})") for p in plan["passes"])


def _members(ctx, plan, width):
    """Each member: its thumbnail and a link to its page once ready, else its status."""
    out = []
    for m in plan["members"]:
        key, status = m["key"], member_status(ctx, m["key"])
        readers = html.escape(", ".join(m["readers"]))
        shown = (f'<a href="/gallery/{key}"><img src="/gallery/{key}/thumb.png" width="{width}" '
                 f'alt="frame 0 of the mask of {readers}"></a>' if status == "ready"
                 else f"<code>{key[:16]}</code> {status}")
        out.append(f'<span class="member">{shown}<br>{readers}</span>')
    return f'<div class="grid">{"".join(out)}</div>'


@router.get("/gallery/scenes/{key}")
def scene_page(key: str, ctx: Context = Depends(context)):
    plan = lookup_scene(ctx, key)
    passes = "".join(
        f"<tr><td>{html.escape(p['name'])}</td><td>{p['sampling']}</td><td>{p['spp']}</td>"
        f"<td>{p['size'][0]}x{p['size'][1]}x{p['depth']}</td><td>{p['storage']}</td>"
        f"<td>{html.escape(', '.join(sorted({s['texture'] for s in p['samples']})))}</td></tr>"
        for p in plan["passes"])
    files = scene_files(plan)
    ready = all(member_status(ctx, m["key"]) == "ready" for m in plan["members"])

    def linked(names):
        return ", ".join(f'<a href="/scenes/{key}/files/{html.escape(quote(n))}">{html.escape(n)}</a>'
                         if ready else html.escape(n) for n in names)
    textures = "".join(f"<li>{html.escape(t['name'])}: {html.escape(t['format'])}, {t['bytes']} B: "
                       f"{linked([n for name, n in files if name == t['name']])}</li>"
                       for t in plan["textures"])
    textures += f"<li>{linked([n for name, n in files if name is None])}</li>"
    if not ready:
        textures += "<li>files to download once every mask is ready</li>"
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in plan["notes"])
    body = (f'<p><a href="/">all masks</a> | <a href="/#scenes">all scenes</a></p>'
            f'<h1>scene</h1><code>{key}</code> (<a href="/scenes/{key}">JSON</a>)'
            f"<p>layout {html.escape(plan['layout'])}, engine {html.escape(str(plan['engine_version']))}, "
            f"{plan['bytes']} B of textures</p>"
            f"<h2>Passes</h2><table><tr><th>pass</th><th>sampling</th><th>spp</th><th>W x H x D</th>"
            f"<th>storage</th><th>texture</th></tr>{passes}</table>"
            f"<h2>Members</h2>{_members(ctx, plan, THUMB_MIN)}"
            f"<h2>Files</h2><ul>{textures}</ul><h2>Notes</h2><ul>{notes}</ul>")
    return _page(f"scene {key[:16]}", body)


@router.get("/gallery/{key}")
def mask_page(key: str, ctx: Context = Depends(context)):
    row, record = _ready(ctx, key)
    spec, q = record["spec"], record.get("quality") or {}
    figures = "".join(f"<tr><th>{n}</th><td>{_figure(q.get(n))}</td></tr>"
                      for n in ("lf_xy", "lf_z", "fast_error_last", "histogram_deviation"))
    params = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(json.dumps(v))}</td></tr>"
                     for k, v in spec.items())
    listed = record["files"] + [{"name": "mask.json", "bytes": row["bytes"] - sum(
        f["bytes"] for f in record["files"])}]
    files = "".join(f'<li><a href="/masks/{key}/files/{html.escape(f["name"])}">'
                    f'{html.escape(f["name"])}</a> ({f["bytes"]} B)</li>' for f in listed)
    body = (f'<p><a href="/">all masks</a></p><h1>{html.escape(_label(spec))}</h1><code>{key}</code>'
            f'<div class="grid"><div class="card"><img src="/gallery/{key}/thumb.png" alt="frame 0"><br>frame 0</div>'
            f'<div class="card"><img src="/gallery/{key}/spectrum.png" alt="XY spectrum"><br>'
            f'DFT(XY), log power, DC removed</div>'
            f'<div class="card">{_svg_curve(q.get("fast_error") or [])}<br>temporal error '
            f'(gauss 1.3435 + EMA 0.1)</div></div>'
            f"<h2>Figures</h2><table>{figures}</table><h2>Parameters</h2><table>{params}</table>"
            f"<h2>Files</h2><ul>{files}</ul>")
    return _page(_label(spec), body)


@router.get("/gallery/{key}/{image}.png")
def mask_image(key: str, image: str, ctx: Context = Depends(context)):
    row, _ = _ready(ctx, key)
    if image not in ("thumb", "spectrum"):
        raise HTTPException(404, f"image: no image {image!r}")
    try:
        data = _images(ctx.cache, key, row["record_sha256"])[image]
    except Corrupt as e:
        raise HTTPException(404, f"key: {e}") from None
    return Response(data, media_type="image/png", headers={"Cache-Control": "no-cache"})
