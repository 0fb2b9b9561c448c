"""What the routers share: the service's parts (one Context per app, reached through a
dependency) and the checks that routes declare as FastAPI dependencies. The checks are
async functions that do no I/O, so they cost no thread hop on every request.

Errors are raised as HTTPException(status, "field: message"), which FastAPI answers as
JSON {"detail": "field: message"}: one style for every route.
"""
import hmac
import ipaddress
import logging
import re
import sqlite3
import time
from dataclasses import dataclass, field

from fastapi import HTTPException, Request
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from stbn.service.cache import KEY_RE
from stbn.service.hits import Hits, Stamps

log = logging.getLogger("stbn.service")
SHORT_KEY_RE = re.compile(r"[0-9a-f]{16}")


@dataclass
class Context:
    """The parts one app serves from (create_app puts it in app.state.stbn)."""
    cfg: object
    store: object
    cache: object
    runner: object
    touched: dict = field(default_factory=dict)   # key -> when its use was last stored
    hits: Hits = field(default_factory=Hits)      # answers of ready masks, parsed bodies
    stamps: Stamps = None                         # rows' stamps, read in rounds (service.hits)

    def __post_init__(self):
        read = getattr(self.store, "astamps", None)     # Redis: on the event loop
        self.stamps = Stamps(read or (lambda keys: run_in_threadpool(self.store.stamps, keys)))

    def lookup(self, key, short=False):
        """The row of key; 404 if there is none. short: also the one row whose key starts
        with these 16 hex digits (what `generate --report` and the gallery show)."""
        if short and SHORT_KEY_RE.fullmatch(key):
            found = self.store.keys_starting(key)
            if len(found) > 1:
                raise HTTPException(404, f"key: {key} is the start of several masks' keys; give all 64 digits")
            key = found[0] if found else key
        row = self.store.get(key) if KEY_RE.fullmatch(key) else None
        if row is None:
            raise HTTPException(404, f"key: no mask {key} on this server")
        return row

    def touch(self, key):
        """Store that key was used (for LRU eviction), at most every lease / 4."""
        now = time.time()
        if now - self.touched.get(key, 0.0) > self.cfg.lease_s / 4:
            self.touched[key] = now
            try:
                self.store.touch(key)
            except sqlite3.Error as e:      # serving must not depend on writing (full disk)
                log.warning("could not record the use of %s: %s", key, e)

    def check_workers(self):
        """503 before a new job is queued where no worker would run it. The runner's
        alive(): this process's workers, or with --broker the `stbn worker`s heard
        from within redis_store.WORKER_TTL_S. Else, without --broker, a `stbn serve`
        with workers on this cache that said so within a lease (Store.worker_seen)."""
        if self.runner.alive():
            return
        seen = self.store.last_worker_seen()
        ago = None if seen is None else time.time() - seen
        if self.cfg.broker or ago is None or ago > self.cfg.lease_s:
            start = ("`stbn worker` with this service's --broker" if self.cfg.broker else
                     "`stbn serve --workers N` on this cache")
            raise HTTPException(503, f"workers: no worker has been seen"
                                f"{'' if ago is None else f' for {ago:.0f} s'}: start {start}",
                                {"Retry-After": "5"})

    def regenerate(self, key, why):
        """A ready entry is corrupt: make it again. The entry goes first, so that no
        worker can adopt it as a finished one; then the row is queued again."""
        self.cache.discard(key)
        self.hits.forget(key)
        self.store.requeue(key, f"regenerating: {why}")
        self.runner.submit(key)


async def context(request: Request) -> Context:
    return request.app.state.stbn


def host_allowed(host_header, bound):
    """Whether a Host header names this server: an IP literal, a localhost name or the
    bound name. DNS rebinding needs a name the attacker controls, so other names are
    refused when no tokens protect the service."""
    host = (host_header or "").strip().lower()
    if host.startswith("["):
        host = host[1:].partition("]")[0]
    elif host.count(":") == 1:
        host = host.partition(":")[0]
    host = host.rstrip(".")
    if not host:
        return False
    if host == "localhost" or host.endswith(".localhost") or host == bound.lower():
        return True
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


# The checks below read the Context from the request rather than through
# Depends(context): each sub-dependency costs FastAPI's solver time on every request.

async def check_host(request: Request):
    """Every route: without tokens, only Host names that DNS rebinding cannot forge."""
    ctx = request.app.state.stbn
    if not ctx.cfg.tokens and not host_allowed(request.headers.get("host"), ctx.cfg.host):
        raise HTTPException(403, "host: this server answers only to its own address "
                            "(IP, localhost or --host) unless it has tokens")


async def require_token(request: Request):
    """Routes that write: a bearer token from the server's list, if it has one."""
    ctx = request.app.state.stbn
    if not ctx.cfg.tokens:
        return
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not token:
        raise HTTPException(401, "authorization: this server needs 'Authorization: Bearer TOKEN'",
                            {"WWW-Authenticate": "Bearer"})
    if not any(hmac.compare_digest(token.strip().encode(), t.encode()) for t in ctx.cfg.tokens):
        raise HTTPException(403, "authorization: token not accepted")


async def json_body(request: Request) -> bytes:
    """The body of a JSON request, at most cfg.max_body bytes. application/json only:
    a cross-site form or text/plain POST needs no preflight, so it is refused."""
    ctx = request.app.state.stbn
    media = request.headers.get("content-type", "").partition(";")[0].strip().lower()
    if media != "application/json":
        raise HTTPException(415, "content-type: must be application/json")
    limit = ctx.cfg.max_body
    declared = request.headers.get("content-length", "0")
    if not declared.isdigit() or int(declared) > limit:
        raise HTTPException(413, f"body: must be at most {limit} bytes")
    body = b""
    try:
        async for chunk in request.stream():
            body += chunk
            if len(body) > limit:
                raise HTTPException(413, f"body: must be at most {limit} bytes")
    except ClientDisconnect:     # gone, or cut off for being too slow (service.http)
        raise HTTPException(400, "body: the client went away before sending it") from None
    return body
