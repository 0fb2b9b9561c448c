"""Routes of masks: ask for one, its status, cancel or evict it, the list, and health.

Everything about specs comes from stbn.spec, so new kinds need nothing here; spec
errors carry the CLI's exact line. SQLite, file and sha256 work runs in the thread pool
(plain functions), never on the event loop: the async handlers of POST and GET only
serve a kept answer of a ready mask (service.hits) after a non-blocking check of its
row, and hand everything else to a thread.
"""
import json
import math
import time
from typing import Literal

from fastapi import APIRouter, Depends, HTTPException, Query
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

import stbn
from stbn import spec as specs
from stbn.fields import FORMATS, LAYOUTS, MAX_AXIS, SIZE_TEXT
from stbn.kinds import KINDS
from stbn.service.cache import RECORD, Corrupt
from stbn.service.deps import Context, context, json_body, require_token
from stbn.service.hits import stamp
from stbn.service.store import STATUSES, QueueFull

router = APIRouter()


def spec_schema():
    """JSON schema of a POST /masks body, built from the fields of every kind."""
    kinds = list(KINDS)
    props = {"kind": {"type": "string", "enum": kinds}}
    for kind in kinds:
        for f in specs.fields_of(kind):
            d = f.default
            props.setdefault(f.name, {"type": f.json_type} if d is None else
                             {"type": "array", "items": {"type": "integer"}} if isinstance(d, list)
                             else {"type": "integer" if isinstance(d, int) else
                                   "number" if isinstance(d, float) else "string"})
    for alias in specs.ALIASES:
        props.setdefault(alias, {"type": "number"})
    # The common fields' ranges are public in stbn.spec; a kind's own checks are not.
    # size: one rule with the CLI's (fields.check_size): [W, H], [W, H, D], [W, H, D, T]
    # or the text "WxHxD"; W*H*D*T is bounded too (a 422 names it).
    props["size"] = {"oneOf": [
        {"type": "array", "items": {"type": "integer", "minimum": 1, "maximum": MAX_AXIS},
         "minItems": 2, "maxItems": 4},
        {"type": "string", "pattern": SIZE_TEXT}]}
    props["format"] = {"type": "string", "enum": list(FORMATS)}
    props["layout"] = {"type": "string", "enum": list(LAYOUTS)}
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
    """(spec, key) of a request body. The JSON is parsed first and its kind decides:
    specs that read an image are made anew each time (the key holds the image's hash),
    and only from the server's image folder."""
    raw = _json(body)
    if isinstance(raw, dict) and raw.get("kind") in IMAGE_KINDS:
        return parse_image_spec(raw, cfg)
    spec = specs.normalize(raw)
    return spec, specs.spec_key(spec)


IMAGE_KINDS = ("envmap",)       # kinds whose spec names a file that the server reads
# What a client may learn of a file it named: nothing about paths, existence or bytes.
IMAGE_ERRORS = {"image": "must name a readable lat-long EXR or HDR file in the server's image folder",
                "image_sha256": "does not match the content of the named image"}


def parse_image_spec(raw, cfg):
    from stbn.service.config import server_image
    path = server_image(raw.get("image"), cfg.image_dir)
    try:
        spec = specs.normalize({**raw, "image": path})
    except specs.SpecError as e:
        if e.field in IMAGE_ERRORS:
            raise specs.SpecError(e.field, IMAGE_ERRORS[e.field]) from None
        raise
    return spec, specs.spec_key(spec)


def _json(body):
    try:
        return json.loads(body)
    except (ValueError, RecursionError):
        raise specs.SpecError("body", "must be a JSON object (the mask spec)") from None


def resource(ctx, row):
    """The JSON of a mask; a ready entry found corrupt is queued again on the way."""
    key = row["key"]
    record = None
    if row["status"] == "ready":
        try:
            record = ctx.cache.record(key, row["record_sha256"])
        except Corrupt as e:
            ctx.regenerate(key, e)
            row = ctx.store.get(key) or row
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
        ctx.touch(key)
    return out


def answer(ctx, row, accepted=200):
    """The resource; while active with Retry-After (and `accepted` as the status).
    A ready answer built from this row is kept for the next hits (service.hits)."""
    body = resource(ctx, row)
    if body["status"] in ("queued", "running"):
        return JSONResponse(body, status_code=accepted,
                            headers={"Location": body["url"], "Retry-After": "1"})
    response = JSONResponse(body)
    if body["status"] == row["status"] == "ready" and body["files"]:    # its record was read
        ctx.hits.keep(row["key"], stamp(row), response.body)
    return response


async def kept_answer(ctx, key):
    """The kept answer of a ready mask if its row has not changed since, else None."""
    kept = ctx.hits.answer(key)
    if kept is None:
        return None
    now = await ctx.stamps.get(key)
    return Response(kept[1], media_type="application/json") if now == kept[0] else None


def headers_only(response):
    """A HEAD answer: the GET answer's status and headers (with its Content-Length)."""
    return Response(status_code=response.status_code, headers=dict(response.headers))


LINKS = {"links": {name: {"operationId": op, "parameters": {"key": "$response.body#/key"}}
                   for name, op in (("status", "get_mask"), ("cancel", "delete_mask"))}}


@router.post("/masks", summary="Ask for a mask (200 ready, 202 queued)", operation_id="post_mask",
             dependencies=[Depends(require_token)],
             responses={200: LINKS, 202: {"description": "Queued or running", **LINKS}},
             openapi_extra={"requestBody": {"required": True, "content": {
                 "application/json": {"schema": spec_schema()}}}})
async def post_mask(body: bytes = Depends(json_body), ctx: Context = Depends(context)):
    parsed = ctx.hits.parsed(body)
    if parsed is not None and (hit := await kept_answer(ctx, parsed[1])) is not None:
        return hit
    return await run_in_threadpool(_post, ctx, body, parsed)


def _post(ctx, body, parsed):
    cfg, store = ctx.cfg, ctx.store
    if parsed is None:
        try:
            spec, key = _parse(body, cfg)
        except specs.SpecError as e:
            raise HTTPException(422, str(e)) from None
        try:
            check_limits(spec, cfg)
        except specs.SpecError as e:
            raise HTTPException(413, str(e)) from None
        if spec["kind"] not in IMAGE_KINDS:     # the same bytes give the same spec
            ctx.hits.keep_parsed(body, (spec, key))
    else:
        spec, key = parsed
    row = store.get(key)
    if row is None or row["status"] in ("failed", "cancelled"):
        ctx.check_workers()
        try:
            row = store.submit(key, spec, cfg.max_queue)
        except QueueFull:
            raise HTTPException(503, f"queue: full ({cfg.max_queue} jobs); try again later",
                                {"Retry-After": "5"}) from None
        ctx.runner.submit(key)
    return answer(ctx, row, accepted=202)


@router.get("/masks/{key}", summary="Status, progress, files and figures of a mask",
            operation_id="get_mask")
async def get_mask(key: str, ctx: Context = Depends(context)):
    hit = await kept_answer(ctx, key)
    return hit or await run_in_threadpool(lambda: answer(ctx, ctx.lookup(key, short=True)))


@router.head("/masks/{key}", include_in_schema=False)
async def head_mask(key: str, ctx: Context = Depends(context)):
    return headers_only(await get_mask(key, ctx))


@router.delete("/masks/{key}", summary="Cancel a job, or evict a mask from the cache",
               operation_id="delete_mask", dependencies=[Depends(require_token)])
def delete_mask(key: str, ctx: Context = Depends(context)):
    row = ctx.lookup(key)
    ctx.hits.forget(key)
    if row["status"] in ("queued", "running"):
        ctx.store.cancel(key)
        return answer(ctx, ctx.store.get(key) or row)
    if ctx.store.forget(key, row["status"]):
        ctx.cache.discard(key)
    return Response(status_code=204)


@router.get("/masks", summary="List masks, newest first")
def list_masks(offset: int = Query(0, ge=0, le=2**31), limit: int = Query(50, ge=1, le=500),
               status: Literal[STATUSES] | None = None, ctx: Context = Depends(context)):
    total, rows = ctx.store.list(offset, limit, status)
    items = [{"key": r["key"], "url": f"/masks/{r['key']}", "status": r["status"],
              "progress": r["progress"], "spec": json.loads(r["spec"]), "bytes": r["bytes"],
              "created": r["created"], "updated": r["updated"]} for r in rows]
    nxt = offset + len(rows)
    more = f"/masks?offset={nxt}&limit={limit}" + (f"&status={status}" if status else "")
    return {"items": items, "offset": offset, "limit": limit, "total": total,
            "next": more if nxt < total else None}


@router.get("/healthz", summary="Liveness, queue depth and cache size")
def healthz(ctx: Context = Depends(context)):
    jobs, cache_bytes = ctx.store.counts()
    seen = ctx.store.last_worker_seen()
    return {"ok": True, "engine_version": stbn.ENGINE_VERSION, "jobs": jobs,
            "cache_bytes": cache_bytes + ctx.cache.scene_bytes(), "cache_max_bytes": ctx.cfg.max_bytes,
            "workers": ctx.runner.alive(),
            "worker_seen_s": None if seen is None else round(max(0.0, time.time() - seen), 3)}
