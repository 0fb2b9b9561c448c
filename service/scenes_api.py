"""POST /scenes: a scene manifest in, its plan and one queued mask per member out.

Each member is an ordinary mask spec, so it is queued, cached and served under its own
key exactly as a POST /masks of the same spec would be (and shared with it); the
client downloads the members from /masks/{key} and writes the engine textures itself.
"""
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from stbn import scene
from stbn import spec as specs
from stbn.service.store import QueueFull


def _error(status, detail, headers=None):
    return JSONResponse({"detail": detail}, status_code=status, headers=headers)


def router(cfg, store, runner, authorize):
    """The /scenes routes; authorize(request) is the API's token check (None: allowed)."""
    from stbn.service.api import check_limits
    api = APIRouter()

    @api.post("/scenes", summary="Plan a scene and queue its masks (200 all ready, 202 some queued)",
              operation_id="post_scene",
              openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
                  "schema": {"type": "object", "description": "a scene manifest (see `stbn scene plan --help`)"}}}}})
    async def post_scene(request: Request):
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
        try:
            plan = scene.plan(scene.parse(scene.loads(body, "json")))
        except specs.SpecError as e:
            return _error(422, str(e))
        try:
            for m in plan["members"]:
                check_limits(m["spec"], cfg)
        except specs.SpecError as e:
            return _error(413, f"pass {m['readers'][0]}: {e}")
        members = []
        for m in plan["members"]:
            row = store.get(m["key"])
            if row is None or row["status"] in ("failed", "cancelled"):
                try:
                    row = store.submit(m["key"], m["spec"], cfg.max_queue)
                except QueueFull:    # the members queued so far stay queued; sending again is safe
                    return _error(503, f"queue: full ({cfg.max_queue} jobs); try again later",
                                  {"Retry-After": "5"})
                runner.submit(m["key"])
            members.append({"key": m["key"], "url": f"/masks/{m['key']}", "status": row["status"],
                            "readers": m["readers"]})
        waiting = any(m["status"] != "ready" for m in members)
        return JSONResponse({"plan": plan, "members": members,
                             "status": "waiting" if waiting else "ready"},
                            status_code=202 if waiting else 200,
                            headers={"Retry-After": "1"} if waiting else None)

    return api

