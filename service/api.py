"""The REST API: masks by key, their files, the list and health.

Everything about specs comes from stbn.spec, so new kinds need nothing here. Errors
are JSON {"detail": "field: message"}; spec errors carry the CLI's exact line.
"""
import functools
import hmac
import json
import math
import time
from typing import Literal

from fastapi import FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response, StreamingResponse
from starlette.exceptions import HTTPException

import stbn
from stbn import spec as specs
from stbn.service import gallery
from stbn.service.cache import KEY_RE, RECORD, Corrupt
from stbn.service.store import STATUSES, QueueFull

IMMUTABLE = "public, max-age=31536000, immutable"
CONTENT_TYPES = {"png": "image/png", "exr": "image/x-exr", "tif": "image/tiff",
                 "npy": "application/octet-stream", "json": "application/json"}


def _error(status, detail, headers=None):
    return JSONResponse({"detail": detail}, status_code=status, headers=headers)


def spec_schema():
    """JSON schema of a POST /masks body, built from the fields of every kind."""
    kinds = list(specs.KINDS)
    props = {"kind": {"type": "string", "enum": kinds}}
    for kind in kinds:
        for f in specs.fields_of(kind):
            d = f.default
            props.setdefault(f.name, {"type": "array", "items": {"type": "integer"}} if isinstance(d, list)
                             else {"type": "integer" if isinstance(d, int) else
                                   "number" if isinstance(d, float) else "string"})
    for alias in specs.ALIASES:
        props.setdefault(alias, {"type": "number"})
    # The common fields' ranges are public in stbn.spec; a kind's own checks are not.
    props["size"] = {"type": "array", "items": {"type": "integer", "minimum": 1, "maximum": specs.MAX_AXIS},
                     "minItems": 3, "maxItems": 3}
    props["format"] = {"type": "string", "enum": list(specs.FORMATS)}
    props["layout"] = {"type": "string", "enum": list(specs.LAYOUTS)}
    props["seed"] = {"type": "integer", "minimum": 0, "maximum": 2**63 - 1}
    return {"type": "object", "properties": props, "additionalProperties": False,
            "example": {"kind": kinds[0], "size": [64, 64, 16], "sigma": 1.9, "seed": 0,
                        "format": "png16"}}


def check_limits(spec, cfg):
    """This server's limits (tighter than the spec's); SpecError naming the field."""
    for name, value in spec.items():
        if name == "size" and math.prod(value) > cfg.max_voxels:
            raise specs.SpecError(name, f"W*H*D must be at most {cfg.max_voxels} on this server, "
                                        f"got {math.prod(value)}")
        if name.startswith("sigma") and isinstance(value, (int, float)) and value > cfg.max_sigma:
            raise specs.SpecError(name, f"must be at most {cfg.max_sigma:g} on this server, got {value:g}")
        if name == "iterations" and value > cfg.max_iterations:
            raise specs.SpecError(name, f"must be at most {cfg.max_iterations} on this server, got {value}")


def _parse(body, cfg):
    """(spec, key) of a request body. Specs that read an image are made anew each time
    (the key holds the image's hash); the rest are cached by their bytes."""
    if b"envmap" in body:                   # cheap test first: cache hits stay fast
        raw = _json(body)
        if isinstance(raw, dict) and raw.get("kind") == "envmap":
            from stbn.service.config import server_image
            spec = specs.normalize({**raw, "image": server_image(raw.get("image"), cfg.image_dir)})
            return spec, specs.spec_key(spec)
    return _parse_cached(body)


def _json(body):
    try:
        return json.loads(body)
    except (ValueError, RecursionError):
        raise specs.SpecError("body", "must be a JSON object (the mask spec)") from None


@functools.lru_cache(maxsize=4096)
def _parse_cached(body):
    spec = specs.normalize(_json(body))
    return spec, specs.spec_key(spec)


def _range(header, size):
    """(start, end) of a single 'bytes=' range, None to send everything, or 'bad'."""
    if not header or not header.startswith("bytes=") or "," in header:
        return None
    first, _, last = header[6:].strip().partition("-")
    try:
        if first == "":
            start, end = max(0, size - int(last)), size - 1
        else:
            start, end = int(first), min(int(last), size - 1) if last else size - 1
    except ValueError:
        return None
    return (start, end) if 0 <= start <= end and start < size else "bad"


async def _chunks(f, start, length):
    try:
        f.seek(start)
        while length > 0:
            block = f.read(min(length, 1 << 20))
            if not block:
                break
            length -= len(block)
            yield block
    finally:
        f.close()


def create_app(cfg, store, cache, runner):
    # Handlers are async and call SQLite and the file system directly: each call is
    # short (WAL readers never wait), and a thread hop per request costs more.
    app = FastAPI(title="stbn mask service", version=stbn.__version__,
                  description="Spatiotemporal blue-noise masks, generated once and shared by key.")
    touched = {}   # key -> when this process last stored its use (LRU), to write rarely

    @app.exception_handler(RequestValidationError)
    async def _invalid(request, exc):
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err.get("loc", ())[1:]) or "request"
        return _error(422, f"{where}: {err.get('msg', 'invalid')}")

    def authorize(request):
        if not cfg.tokens:
            return None
        scheme, _, token = request.headers.get("authorization", "").partition(" ")
        if scheme.lower() != "bearer" or not token:
            return _error(401, "authorization: this server needs 'Authorization: Bearer TOKEN'",
                          {"WWW-Authenticate": "Bearer"})
        if not any(hmac.compare_digest(token.strip().encode(), t.encode()) for t in cfg.tokens):
            return _error(403, "authorization: token not accepted")
        return None

    def touch(key):
        now = time.time()
        if now - touched.get(key, 0.0) > cfg.lease_s / 4:
            touched[key] = now
            store.touch(key)

    def ready_record(row):
        """The checked record of a ready row; a corrupt entry is queued again (None)."""
        try:
            return cache.record(row["key"], row["record_sha256"])
        except Corrupt as e:
            regenerate(row["key"], e)
            return None

    def regenerate(key, why):
        # Only the row changes here: it is no longer ready, so nothing of the entry is
        # served, and the worker that claims the job clears the folder.
        store.requeue(key, f"regenerating: {why}")
        runner.submit(key)

    def resource(row):
        key = row["key"]
        record = ready_record(row) if row["status"] == "ready" else None
        if row["status"] == "ready" and record is None:
            row = store.get(key) or row
        out = {"key": key, "url": f"/masks/{key}", "status": row["status"],
               "progress": row["progress"], "phase": row["phase"],
               "phase_done": row["phase_done"], "phase_total": row["phase_total"],
               "error": row["error"], "spec": json.loads(row["spec"]),
               "created": row["created"], "updated": row["updated"],
               "files": [], "quality": None, "timings": None}
        if record is not None:
            files = record["files"] + [{"name": RECORD, "bytes": row["bytes"] - sum(
                f["bytes"] for f in record["files"]), "sha256": row["record_sha256"]}]
            out["files"] = [{**f, "url": f"/masks/{key}/files/{f['name']}"} for f in files]
            out.update(quality=record.get("quality"), timings=record.get("timings"),
                       device=record.get("device"), engine_version=record.get("engine_version"))
            touch(key)
        return out

    def answer(row, accepted=200):
        """The resource; while active with Retry-After (and `accepted` as the status)."""
        body = resource(row)
        if body["status"] in ("queued", "running"):
            return JSONResponse(body, status_code=accepted,
                                headers={"Location": body["url"], "Retry-After": "1"})
        return JSONResponse(body)

    def lookup(key):
        row = store.get(key) if KEY_RE.fullmatch(key) else None
        if row is None:
            raise HTTPException(404, f"key: no mask {key} on this server")
        return row

    links = {"links": {name: {"operationId": op, "parameters": {"key": "$response.body#/key"}}
                       for name, op in (("status", "get_mask"), ("cancel", "delete_mask"))}}
    @app.post("/masks", summary="Ask for a mask (200 ready, 202 queued)", operation_id="post_mask",
              responses={200: links, 202: {"description": "Queued or running", **links}},
              openapi_extra={"requestBody": {"required": True, "content": {
                  "application/json": {"schema": spec_schema()}}}})
    async def post_mask(request: Request):
        denied = authorize(request)
        if denied:
            return denied
        declared = request.headers.get("content-length", "0")
        if not declared.isdigit() or int(declared) > cfg.max_body:
            return _error(413, f"body: must be at most {cfg.max_body} bytes")
        body = b""
        async for chunk in request.stream():
            body += chunk
            if len(body) > cfg.max_body:
                return _error(413, f"body: must be at most {cfg.max_body} bytes")
        return _post(body)

    def _post(body):
        try:
            spec, key = _parse(body, cfg)
        except specs.SpecError as e:
            return _error(422, str(e))
        try:
            check_limits(spec, cfg)
        except specs.SpecError as e:
            return _error(413, str(e))
        row = store.get(key)
        if row is None or row["status"] in ("failed", "cancelled"):
            try:
                row = store.submit(key, spec, cfg.max_queue)
            except QueueFull:
                return _error(503, f"queue: full ({cfg.max_queue} jobs); try again later",
                              {"Retry-After": "5"})
            runner.submit(key)
        return answer(row, accepted=202)

    @app.get("/masks/{key}", summary="Status, progress, files and figures of a mask",
             operation_id="get_mask")
    async def get_mask(key: str):
        return answer(lookup(key))

    @app.delete("/masks/{key}", summary="Cancel a job, or evict a mask from the cache",
                operation_id="delete_mask")
    async def delete_mask(key: str, request: Request):
        denied = authorize(request)
        if denied:
            return denied
        row = lookup(key)
        if row["status"] in ("queued", "running"):
            store.cancel(key)
            return answer(store.get(key) or row)
        if store.forget(key, row["status"]):
            cache.discard(key)
        return Response(status_code=204)

    @app.get("/masks", summary="List masks, newest first")
    async def list_masks(offset: int = Query(0, ge=0, le=2**31), limit: int = Query(50, ge=1, le=500),
                   status: Literal[STATUSES] | None = None):
        total, rows = store.list(offset, limit, status)
        items = [{"key": r["key"], "url": f"/masks/{r['key']}", "status": r["status"],
                  "progress": r["progress"], "spec": json.loads(r["spec"]), "bytes": r["bytes"],
                  "created": r["created"], "updated": r["updated"]} for r in rows]
        nxt = offset + len(rows)
        more = f"/masks?offset={nxt}&limit={limit}" + (f"&status={status}" if status else "")
        return {"items": items, "offset": offset, "limit": limit, "total": total,
                "next": more if nxt < total else None}

    @app.get("/healthz", summary="Liveness, queue depth and cache size")
    async def healthz():
        jobs, cache_bytes = store.counts()
        return {"ok": True, "engine_version": stbn.ENGINE_VERSION, "jobs": jobs,
                "cache_bytes": cache_bytes, "cache_max_bytes": cfg.max_bytes,
                "workers": runner.alive()}

    @app.get("/masks/{key}/files/{name}", summary="A file of a ready mask (ETag, Range)")
    async def get_file(key: str, name: str, request: Request):
        row = lookup(key)
        if row["status"] != "ready":
            return _error(404, f"name: mask {key} is {row['status']}; files appear when it is ready")
        try:
            record = cache.record(key, row["record_sha256"])
            expected = {f["name"]: f["sha256"] for f in record["files"]}
            expected[RECORD] = row["record_sha256"]
            if name not in expected:     # only names from the record: nothing else is reachable
                return _error(404, f"name: no file {name!r} in mask {key}")
            f = cache.open_file(key, name, expected[name])
        except Corrupt as e:
            regenerate(key, e)
            return _error(503, f"name: {e}; the mask is being made again", {"Retry-After": "2"})
        touch(key)
        etag = f'"{expected[name]}"'
        headers = {"ETag": etag, "Cache-Control": IMMUTABLE, "Accept-Ranges": "bytes"}
        match = request.headers.get("if-none-match")
        if match and (match.strip() == "*" or etag in [t.strip().removeprefix("W/") for t in match.split(",")]):
            f.close()
            return Response(status_code=304, headers=headers)
        size = f.seek(0, 2)
        span = _range(request.headers.get("range"), size)
        if span == "bad":
            f.close()
            return _error(416, f"range: must lie within the {size} bytes of {name}",
                          {**headers, "Content-Range": f"bytes */{size}"})
        start, end = span or (0, size - 1)
        length = end - start + 1 if size else 0
        if span:
            headers["Content-Range"] = f"bytes {start}-{end}/{size}"
        headers["Content-Length"] = str(length)
        return StreamingResponse(_chunks(f, start, length), status_code=206 if span else 200,
                                 media_type=CONTENT_TYPES.get(name.rpartition(".")[2], "application/octet-stream"),
                                 headers=headers)

    gallery.install(app, store, cache)     # / and /gallery pages, offline /docs and /redoc
    return app
