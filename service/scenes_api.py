"""POST /scenes: a scene manifest in, its plan and one queued mask per member out.

Each member is an ordinary mask spec, so it is queued, cached and served under its own
key exactly as a POST /masks of the same spec would be (and shared with it); the
client downloads the members from /masks/{key} and writes the engine textures itself.
The plan itself is recorded in the cache folder under its scene key (Cache.put_scene),
for GET /scenes and the gallery.
"""
import json
import logging
import os
import threading
import time

import anyio
import anyio.to_thread

from fastapi import APIRouter, Depends, HTTPException, Query
from fastapi.responses import FileResponse, JSONResponse, Response

from stbn import scene
from stbn import spec as specs
from stbn.fields import SIGMA_RANGE
from stbn.kernels.taps import AXES
from stbn.kinds import TIMES
from stbn.service.deps import Context, context, json_body, require_token
from stbn.service.cache import Corrupt, sha256_of
from stbn.service.masks_api import parse_image_spec, check_limits
from stbn.service.store import QueueFull

router = APIRouter()
MAX_MEMBERS = 256       # masks one POST /scenes may plan and queue (64 passes x 16 spp: 1024)
log = logging.getLogger("stbn.service")


def manifest_schema():
    """JSON schema of a POST /scenes body (the checks themselves are stbn.scene's)."""
    tile = {"type": "array", "items": {"type": "integer", "minimum": 1, "maximum": scene.MAX_TILE},
            "minItems": 2, "maxItems": 2}
    text = {"type": "string", "maxLength": scene.MAX_TEXT}
    passes = {"type": "object", "additionalProperties": False, "required": ["name", "sampling"],
              "properties": {
                  "name": {"type": "string", "pattern": "^[A-Za-z0-9_-]{1,48}$"},
                  "sampling": {"type": "string", "enum": list(scene.SAMPLINGS)},
                  "spp": {"type": "integer", "minimum": 1, "maximum": scene.MAX_SPP},
                  "bits": {"type": "integer", "minimum": 1, "maximum": 24},
                  "encoding": {"type": "string", "enum": ["unorm", "float"]},
                  "range": {"type": "string", "enum": ["unit", "signed"]},
                  "filter_xy": text, "filter_z": text, "combine": text, "tile": tile,
                  "depth": {"type": "integer", "minimum": 1, "maximum": scene.MAX_DEPTH},
                  "time": {"type": "string", "enum": list(TIMES)},
                  "spp_axis": {"type": "string", "enum": ["none", "w"]},
                  "axes": {"type": "string", "enum": list(AXES)},
                  "sigma_w": {"type": "number", "minimum": SIGMA_RANGE[0],
                              "maximum": SIGMA_RANGE[1]},
                  "image": {"type": "string", "minLength": 1, "maxLength": scene.MAX_IMAGE_NAME}}}
    for name, _, meaning in scene.PASS_FIELDS:
        passes["properties"][name]["description"] = meaning
    top = {"type": "object", "additionalProperties": False, "required": ["pass"], "properties": {
        "tile": tile, "layout": {"type": "string", "enum": list(scene.LAYOUTS)},
        "seed": {"type": "integer", "minimum": 0, "maximum": 2**63 - 1 - scene.MAX_SPP},
        "max_depth": {"type": "integer", "minimum": 1, "maximum": scene.MAX_DEPTH},
        "pass": {"type": "array", "items": passes, "minItems": 1, "maxItems": scene.MAX_PASSES}},
        "example": {"tile": [64, 64], "layout": "ktx2", "pass": [
            {"name": "dither", "sampling": "scalar", "bits": 8, "depth": 16}]}}
    for name, _, meaning in scene.TOP_FIELDS:
        top["properties"][name]["description"] = meaning
    return top


@router.post("/scenes", summary="Plan a scene and queue its masks (200 all ready, 202 some queued)",
             operation_id="post_scene", dependencies=[Depends(require_token)],
             openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
                 "schema": manifest_schema()}}}})
async def post_scene(body: bytes = Depends(json_body), ctx: Context = Depends(context)):
    # Planned and queued in a thread, one scene at a time: posters waiting their turn
    # hold no thread, and only one competes with the event loop for the interpreter.
    return await anyio.to_thread.run_sync(_post_scene, body, ctx, limiter=PLANNER)


PLANNER = anyio.CapacityLimiter(1)


def _post_scene(body, ctx):
    cfg, store = ctx.cfg, ctx.store
    try:
        parsed = scene.parse(scene.loads(body, "json"))
        masks = sum(1 if p["spp_axis"] == "w" else p["spp"] for p in parsed["passes"])
        if masks > MAX_MEMBERS:     # refused before any planning or queueing
            raise specs.SpecError("pass", f"at most {MAX_MEMBERS} masks a scene on this server (the sum "
                                          f"of each pass's spp, 1 for spp_axis = w), got {masks}")
        # An envmap pass's image is a name in --image-dir, checked as POST /masks checks it.
        plan = scene.plan(parsed, lambda raw: parse_image_spec(raw, cfg)[0])
    except specs.SpecError as e:
        raise HTTPException(422, str(e)) from None
    for m in plan["members"]:
        try:
            check_limits(m["spec"], cfg)
        except specs.SpecError as e:
            raise HTTPException(413, f"pass {m['readers'][0]}: {e}") from None
    def queue():
        members = []
        for m in plan["members"]:
            row = store.get(m["key"])
            if row is None or row["status"] in ("failed", "cancelled"):
                ctx.check_workers()   # 503 at the first new member: none queued before it
                try:
                    row = store.submit(m["key"], m["spec"], cfg.max_queue)
                except QueueFull:    # the members queued so far stay queued; sending again is safe
                    raise HTTPException(503, f"queue: full ({cfg.max_queue} jobs); try again later",
                                        {"Retry-After": "5"}) from None
                ctx.runner.submit(m["key"])
            elif row["status"] == "ready":
                ctx.touch(m["key"])  # in use again: not the next one evicted
            members.append({"key": m["key"], "url": f"/masks/{m['key']}", "status": row["status"],
                            "readers": m["readers"]})
        return members
    try:           # recorded only once its members are queued (Cache.put_scene)
        key, members = ctx.cache.put_scene(plan, queue)
    except OSError as e:
        log.warning("could not record a scene: %s", e)
        raise HTTPException(503, "storage: could not record the scene; try again later",
                            {"Retry-After": "30"}) from None
    if cfg.max_bytes is not None:      # scene records count toward the cache too
        ctx.cache.evict(store, cfg.max_bytes, time.time() - cfg.lease_s)
    waiting = any(m["status"] != "ready" for m in members)
    return JSONResponse({"key": key, "url": f"/scenes/{key}", "plan": plan, "members": members,
                         "status": "waiting" if waiting else "ready"},
                        status_code=202 if waiting else 200,
                        headers={"Retry-After": "1"} if waiting else None)


def member_status(ctx, key):
    """A member's status now; "absent" once it has been evicted or deleted."""
    row = ctx.store.get(key)
    return "absent" if row is None else row["status"]


def lookup_scene(ctx, key):
    """The recorded plan of key; 404 if there is none."""
    plan = ctx.cache.scene(key)
    if plan is None:
        raise HTTPException(404, f"key: no scene {key} on this server")
    return plan


@router.get("/scenes", summary="List recorded scenes, newest first")
def list_scenes(offset: int = Query(0, ge=0, le=2**31), limit: int = Query(50, ge=1, le=500),
                ctx: Context = Depends(context)):
    keys = ctx.cache.scene_keys()
    items = []
    for key in keys[offset:offset + limit]:
        plan = ctx.cache.scene(key)
        if plan is not None:         # removed meanwhile
            items.append({"key": key, "url": f"/scenes/{key}",
                          "passes": [p["name"] for p in plan["passes"]],
                          "members": [m["key"] for m in plan["members"]]})
    nxt = offset + limit
    return {"items": items, "offset": offset, "limit": limit, "total": len(keys),
            "next": f"/scenes?offset={nxt}&limit={limit}" if nxt < len(keys) else None}


@router.get("/scenes/{key}", summary="A recorded scene: its plan and each member's status now",
            operation_id="get_scene")
def get_scene(key: str, ctx: Context = Depends(context)):
    plan = lookup_scene(ctx, key)
    members = [{"key": m["key"], "url": f"/masks/{m['key']}", "status": member_status(ctx, m["key"]),
                "readers": m["readers"]} for m in plan["members"]]
    now = {m["status"] for m in members}
    return {"key": key, "url": f"/scenes/{key}", "plan": plan, "members": members,
            "status": "ready" if now == {"ready"} else "waiting" if now & {"queued", "running"}
            else "incomplete"}


BUILDER = threading.Lock()       # one scene build at a time in a process


def built_scene(ctx, key, plan):
    """scene.json of the scene's textures, built from its members into the cache's
    builds/KEY on first use (scene_output.build, as `stbn scene request` writes them);
    409 while a member is not ready."""
    from stbn.scene_output import RECORD, build, member_values
    folder = ctx.cache.builds / key
    with BUILDER:
        try:
            return json.loads((folder / RECORD).read_bytes())
        except (FileNotFoundError, ValueError):
            pass

        def values_of(member):
            row = ctx.store.get(member["key"])
            status = "absent" if row is None else row["status"]
            try:
                if status == "ready":
                    ctx.cache.record(member["key"], row["record_sha256"])     # its files checked
                    return member_values(ctx.cache.entry(member["key"]), member)
            except Corrupt as e:
                ctx.regenerate(member["key"], e)
                status = "being made again"
            raise HTTPException(409, f"key: the mask of {', '.join(member['readers'])} is {status}; "
                                     "the scene's files are built once every mask is ready "
                                     f"(POST /scenes makes them)")
        ctx.cache.discard_build(key)       # a build whose record did not read back
        record = build(plan, folder, values_of)
        try:                               # in use: not the next scene evicted
            os.utime(ctx.cache.scenes / f"{key}.json")
        except FileNotFoundError:
            pass
    if ctx.cfg.max_bytes is not None:      # built textures count toward the cache
        ctx.cache.evict(ctx.store, ctx.cfg.max_bytes, time.time() - ctx.cfg.lease_s)
    return record


def scene_files(plan):
    """(texture name or None, file name) of every file of a built scene."""
    from stbn.shaders import FILES
    from stbn.textures import file_names
    return ([(t["name"], n) for t in plan["textures"]
             for n in file_names(t["name"], plan["layout"], t["layers"])]
            + [(None, n) for n in FILES.values()] + [(None, "scene.json")])


@router.get("/scenes/{key}/files/{name}", summary="A file of a scene: its textures, shader files "
            "and scene.json, built from its members once all are ready (409 before)",
            operation_id="get_scene_file")
def get_scene_file(key: str, name: str, ctx: Context = Depends(context)):
    plan = lookup_scene(ctx, key)
    if name not in [n for _, n in scene_files(plan)]:      # before any build
        raise HTTPException(404, f"name: scene {key} has no file {name!r}")
    record = built_scene(ctx, key, plan)
    digests = {f["name"]: f["sha256"] for t in record["textures"] for f in t["files"]}
    digests.update((f["name"], f["sha256"]) for f in record["shaders"])
    path = ctx.cache.builds / key / name
    if name in digests:
        try:
            with open(path, "rb") as f:
                ok = sha256_of(f) == digests[name]
        except FileNotFoundError:
            ok = False
        if not ok:                         # built again on the next request
            ctx.cache.discard_build(key)
            raise HTTPException(409, f"name: {name} of scene {key} failed its sha256 check; "
                                     "it is built again on the next request")
    media = "application/json" if name.endswith(".json") else \
        "text/plain; charset=utf-8" if name.startswith("stbn_scene.") else "application/octet-stream"
    return FileResponse(path, media_type=media, headers={"Cache-Control": "no-cache"})


@router.delete("/scenes/{key}", summary="Remove a recorded scene (its masks stay)",
               operation_id="delete_scene", dependencies=[Depends(require_token)])
def delete_scene(key: str, ctx: Context = Depends(context)):
    lookup_scene(ctx, key)
    ctx.cache.delete_scene(key)
    return Response(status_code=204)
