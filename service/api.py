"""The REST API, assembled: create_app() is the one place where the routers (each an
APIRouter module: masks_api, files_api, ...) are included, with the dependencies they
all share, the service's parts in a Context, and the error handlers.

Errors are JSON {"detail": "field: message"} on every route; a server error is
logged with its traceback and answered as one such line, with Connection: close.
"""
import logging
import sqlite3

from fastapi import Depends, FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

import stbn
from stbn.service import files_api, gallery, masks_api, scenes_api, uploads_api
from stbn.service.deps import Context, check_host
from stbn.service.store import storage_full

log = logging.getLogger("stbn.service")


def _error(status, detail, headers=None):
    return JSONResponse({"detail": detail}, status_code=status, headers=headers)


def _server_error(exc):
    # The client gets one line; the connection is closed after it (a server error
    # may have left this one in any state).
    return _error(500, f"server: internal error ({type(exc).__name__}); see the service log",
                  {"Connection": "close"})


ROUTERS = (masks_api.router, files_api.router, uploads_api.router, scenes_api.router, gallery.router)


def answer_head(router):
    """RFC 9110: every GET route answers HEAD. A GET route without a HEAD route of its
    own (one that spares the body's work, as for files) gets one that runs it; uvicorn
    sends its status and headers, Content-Length included, and no body."""
    from fastapi.routing import APIRoute
    heads = {r.path for r in router.routes if "HEAD" in getattr(r, "methods", ())}
    for r in list(router.routes):
        if isinstance(r, APIRoute) and "GET" in r.methods and r.path not in heads:
            router.add_api_route(r.path, r.endpoint, methods=["HEAD"], include_in_schema=False,
                                 name=f"{r.name}_head", dependencies=r.dependencies,
                                 response_class=r.response_class)


def create_app(cfg, store, cache, runner):
    app = FastAPI(title="stbn mask service", version=stbn.__version__,
                  description="Spatiotemporal blue-noise masks, generated once and shared by key.",
                  dependencies=[Depends(check_host)],
                  docs_url=None, redoc_url=None)   # /docs from local files: gallery.py
    app.state.stbn = Context(cfg, store, cache, runner)
    for router in ROUTERS:
        answer_head(router)
        app.include_router(router)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request, exc):
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err.get("loc", ())[1:]) or "request"
        return _error(422, f"{where}: {err.get('msg', 'invalid')}")

    @app.exception_handler(sqlite3.OperationalError)
    async def _storage(request, exc):
        if storage_full(exc):
            log.warning("%s %s: %s", request.method, request.url.path, exc)
            return _error(503, "storage: the server's disk is full; try again later", {"Retry-After": "30"})
        log.error("%s %s failed", request.method, request.url.path, exc_info=exc)
        return _server_error(exc)

    for unavailable in getattr(store, "unavailable", ()):     # Redis down or restarting
        @app.exception_handler(unavailable)
        async def _no_state(request, exc):
            log.warning("%s %s: the job state is unreachable: %s", request.method, request.url.path, exc)
            return _error(503, "state: the service's job store is unreachable; try again later",
                          {"Retry-After": "5"})

    @app.exception_handler(Exception)
    async def _failed(request, exc):
        # Starlette raises the error on after this answer, and uvicorn logs its traceback.
        return _server_error(exc)

    return app
