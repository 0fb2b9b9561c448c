"""Route of a worker that has no cache folder (`stbn worker --server URL`): it uploads a
finished mask, and the service publishes it whole, as a content-addressed store takes
uploads.

    PUT /masks/{key}/upload?owner=OWNER     body: a tar of the entry's flat files
    X-Record-SHA256: sha256 of its mask.json

The body goes to a staging folder beside the entries. mask.json must match the header,
name this key and the job's spec, and list every other file with its size and sha256;
each file is checked against it, and only then is the folder renamed into place (one
rename: no reader ever sees part of it) and the job marked ready. The job must still be
running under this owner: a job cancelled or taken over meanwhile answers 409 and
nothing is published.
"""
import json
import os
import pathlib
import shutil
import tarfile
import tempfile
import time

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from stbn import masks
from stbn.service.cache import KEY_RE, RECORD, sha256_of
from stbn.service.deps import Context, context, require_token
from stbn.service.store import storage_full

router = APIRouter()
MAX_FILES = 64
BYTES_PER_VOXEL = 64           # the largest entry per voxel: several channels, values as npy


def upload_limit(cfg):
    return cfg.max_voxels * BYTES_PER_VOXEL + (1 << 20)


@router.put("/masks/{key}/upload", summary="A worker's finished mask (tar), published whole",
            operation_id="upload_mask", dependencies=[Depends(require_token)], include_in_schema=False)
async def upload_mask(key: str, owner: str, request: Request, ctx: Context = Depends(context)):
    record_sha256 = request.headers.get("x-record-sha256", "")
    if not KEY_RE.fullmatch(record_sha256):
        raise HTTPException(422, "x-record-sha256: must be the sha256 of mask.json (64 hex digits)")
    limit = upload_limit(ctx.cfg)
    declared = request.headers.get("content-length")
    if declared is not None and (not declared.isdigit() or int(declared) > limit):
        # answered before the body is read: the connection cannot carry another request
        raise HTTPException(413, f"body: must be at most {limit} bytes", {"Connection": "close"})
    await run_in_threadpool(_owned, ctx, key, owner)
    try:
        return await _receive(ctx, key, owner, record_sha256, request, limit)
    except OSError as e:
        if not storage_full(e):
            raise
        raise HTTPException(503, "storage: the server's disk is full; try again later",
                            {"Retry-After": "30"}) from None


async def _receive(ctx, key, owner, record_sha256, request, limit):
    fd, tar_path = tempfile.mkstemp(prefix=f".{key}.upload-", suffix=".tar", dir=ctx.cache.entries)
    try:
        size = 0
        with os.fdopen(fd, "wb") as out:
            try:
                async for chunk in request.stream():
                    size += len(chunk)
                    if size > limit:
                        raise HTTPException(413, f"body: must be at most {limit} bytes", {"Connection": "close"})
                    out.write(chunk)
            except ClientDisconnect:
                raise HTTPException(400, "body: the worker went away before sending it") from None
        return await run_in_threadpool(_publish, ctx, key, owner, record_sha256, tar_path)
    finally:
        os.unlink(tar_path)


def _owned(ctx, key, owner):
    row = ctx.lookup(key)
    if row["status"] != "running" or row["owner"] != owner:
        raise HTTPException(409, f"owner: the job of {key} is {row['status']} and not yours any more")
    return row


def _publish(ctx, key, owner, record_sha256, tar_path):
    row = _owned(ctx, key, owner)
    staging = masks.temp_dir(ctx.cache.entries, f".{key}.")     # the umask's mode, as generate()'s entries
    try:
        nbytes = _unpack(tar_path, staging)
        with open(staging / RECORD, "rb") as f:
            if sha256_of(f) != record_sha256:
                raise HTTPException(422, f"{RECORD}: does not match x-record-sha256")
            record = json.load(f)
        if record.get("key") != key or record.get("spec") != json.loads(row["spec"]):
            raise HTTPException(422, f"{RECORD}: is not the record of the job {key}")
        listed = {e["name"]: e for e in record["files"]}
        present = set(os.listdir(staging)) - {RECORD}
        if present != set(listed):
            raise HTTPException(422, f"body: files {sorted(present)} are not those of {RECORD} {sorted(listed)}")
        for name, entry in listed.items():
            with open(staging / name, "rb") as f:
                if sha256_of(f) != entry["sha256"] or os.fstat(f.fileno()).st_size != entry["bytes"]:
                    raise HTTPException(422, f"{name}: does not match its sha256 in {RECORD}")
        _owned(ctx, key, owner)
        ctx.cache.discard(key)           # whatever was there belongs to no ready row
        os.rename(staging, ctx.cache.entry(key))
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if not ctx.store.finish(key, owner, nbytes, record_sha256):
        if (ctx.store.get(key) or {}).get("status") != "ready":
            ctx.cache.discard(key)       # cancelled in the last moment: leave nothing behind
        raise HTTPException(409, f"owner: the job of {key} is not yours any more")
    if ctx.cfg.max_bytes is not None:
        ctx.cache.evict(ctx.store, ctx.cfg.max_bytes, time.time() - ctx.cfg.lease_s)
    return {"key": key, "status": "ready", "bytes": nbytes}


def _unpack(tar_path, folder):
    """Extract a tar of flat regular files; returns their total size. Refuses anything
    else (folders, links, devices, paths, dot names) before a byte is written."""
    try:
        with tarfile.open(tar_path, "r:") as tar:
            members = tar.getmembers()
            if len(members) > MAX_FILES:
                raise HTTPException(422, f"body: at most {MAX_FILES} files")
            for m in members:
                if not m.isreg() or "/" in m.name or m.name.startswith(".") or not m.name:
                    raise HTTPException(422, f"body: {m.name!r} is not a plain file name")
            total = 0
            for m in members:
                with tar.extractfile(m) as src, open(folder / m.name, "xb") as dst:
                    shutil.copyfileobj(src, dst)
                total += m.size
    except (tarfile.TarError, FileExistsError) as e:
        raise HTTPException(422, f"body: not a tar of the mask's files ({e})") from None
    if not (folder / RECORD).is_file():
        raise HTTPException(422, f"body: {RECORD} is missing")
    return total
