"""Route of a worker that has no cache folder (`stbn worker --server URL`): it uploads a
finished mask, and the service publishes it whole, as a content-addressed store takes
uploads.

    PUT /masks/{key}/upload?owner=OWNER     body: a tar of the entry's flat files
    X-Record-SHA256: sha256 of its mask.json

The body goes to a staging folder beside the entries: regular files with plain names
only (no links, devices or sparse files), at most the upload limit in all, counted
before a byte is written. mask.json must match the header, name this key, the job's
spec and this engine version, and list the files that generate() writes for the spec
with their sizes and sha256; each file is checked against it and against what the spec
can give (upload_check: format, shape, pixel type, values), and with `--verify-uploads
N` 1 in N uploads are made again here and compared byte for byte. Only then is the
folder renamed into place (one rename: no reader ever sees part of it) and the job
marked ready, both under the cache's publish lock, so that of two uploads of one job
the one answered 200 is the one published. The job must still be running under this
owner: a job cancelled or taken over meanwhile answers 409 and nothing is published.
"""
import asyncio
import concurrent.futures
import json
import logging
import os
import re
import secrets
import shutil
import tarfile
import tempfile
import time

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

import stbn
from stbn import masks
from stbn.service import upload_check
from stbn.service.cache import KEY_RE, RECORD, sha256_of
from stbn.service.deps import Context, context, require_token
from stbn.service.store import storage_full

router = APIRouter()
log = logging.getLogger("stbn.service.uploads")
MAX_FILES = 64
NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,99}")     # as generate() names files
_verifier = concurrent.futures.ThreadPoolExecutor(1, "stbn-verify")   # one generation at a time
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
        staging, spec, listed, nbytes = await run_in_threadpool(_unpack_checked, ctx, key, owner,
                                                                record_sha256, tar_path)
    finally:
        os.unlink(tar_path)
    try:
        if ctx.cfg.verify_uploads and secrets.randbelow(ctx.cfg.verify_uploads) == 0:
            # on a thread of its own: uploads waiting for it hold none of the API's threads
            sha256s = {n: e["sha256"] for n, e in listed.items()}
            try:
                await asyncio.get_running_loop().run_in_executor(
                    _verifier, upload_check.same_as_local, spec, key, sha256s)
            except upload_check.Refused as e:
                log.error("upload of %s by %s refused: %s", key, owner, e)
                raise HTTPException(422, str(e)) from None
        return await run_in_threadpool(_publish, ctx, key, owner, record_sha256, staging, nbytes)
    finally:
        shutil.rmtree(staging, ignore_errors=True)     # gone already once published


def _owned(ctx, key, owner):
    row = ctx.lookup(key)
    if row["status"] != "running" or row["owner"] != owner:
        raise HTTPException(409, f"owner: the job of {key} is {row['status']} and not yours any more")
    return row


def _unpack_checked(ctx, key, owner, record_sha256, tar_path):
    """(staging folder, spec, {name: file entry}, bytes) of the upload unpacked and
    checked, all but --verify-uploads."""
    row = _owned(ctx, key, owner)
    spec = json.loads(row["spec"])
    staging = masks.temp_dir(ctx.cache.entries, f".{key}.")     # the umask's mode, as generate()'s entries
    try:
        nbytes = _unpack(tar_path, staging, upload_limit(ctx.cfg))
        listed = _record_files(staging, record_sha256, key, spec)
        present = set(os.listdir(staging)) - {RECORD}
        if present != set(listed):
            raise HTTPException(422, f"body: files {sorted(present)} are not those of {RECORD} {sorted(listed)}")
        for name, entry in listed.items():
            with open(staging / name, "rb") as f:
                if sha256_of(f) != entry["sha256"] or os.fstat(f.fileno()).st_size != entry["bytes"]:
                    raise HTTPException(422, f"{name}: does not match its sha256 in {RECORD}")
        try:
            upload_check.check_files(spec, staging)
        except upload_check.Refused as e:
            log.error("upload of %s by %s refused: %s", key, owner, e)
            raise HTTPException(422, str(e)) from None
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return staging, spec, listed, nbytes


def _publish(ctx, key, owner, record_sha256, staging, nbytes):
    """Rename the checked staging folder into place and mark the job ready, both under
    the publish lock; 409 if the job is no longer this owner's."""
    with ctx.cache.publishing():         # checked and renamed as one step (two uploads of one job)
        _owned(ctx, key, owner)
        ctx.cache.discard(key)           # whatever was there belongs to no ready row
        os.rename(staging, ctx.cache.entry(key))
        finished = ctx.store.finish(key, owner, nbytes, record_sha256)
        if not finished and (ctx.store.get(key) or {}).get("status") != "ready":
            ctx.cache.discard(key)       # cancelled in the last moment: leave nothing behind
    if not finished:
        raise HTTPException(409, f"owner: the job of {key} is not yours any more")
    if ctx.cfg.max_bytes is not None:
        ctx.cache.evict(ctx.store, ctx.cfg.max_bytes, time.time() - ctx.cfg.lease_s)
    return {"key": key, "status": "ready", "bytes": nbytes}


def _record_files(staging, record_sha256, key, spec):
    """{name: entry} of the files that the uploaded mask.json lists, once it is shown to
    be the record of this job, in the shape that generate() writes; 422 otherwise."""
    with open(staging / RECORD, "rb") as f:
        if sha256_of(f) != record_sha256:
            raise HTTPException(422, f"{RECORD}: does not match x-record-sha256")
        try:
            record = json.load(f)
        except (ValueError, RecursionError):
            raise HTTPException(422, f"{RECORD}: is not JSON") from None
    if not isinstance(record, dict):
        raise HTTPException(422, f"{RECORD}: must be a JSON object")
    if record.get("key") != key or record.get("spec") != spec or \
            record.get("engine_version") != stbn.ENGINE_VERSION:
        raise HTTPException(422, f"{RECORD}: is not the record of the job {key} (its key, spec "
                                 f"and engine_version {stbn.ENGINE_VERSION})")
    files = record.get("files")
    if not isinstance(files, list) or not all(
            isinstance(e, dict) and isinstance(e.get("name"), str) and NAME_RE.fullmatch(e["name"])
            and type(e.get("bytes")) is int and isinstance(e.get("sha256"), str)
            and KEY_RE.fullmatch(e["sha256"]) for e in files):
        raise HTTPException(422, f"{RECORD}: files must be a list of {{name, bytes, sha256}} "
                                 "(plain names, sha256 as 64 hex digits)")
    listed = {e["name"]: e for e in files}
    expected = upload_check.file_names(spec)
    if sorted(listed) != expected or len(files) != len(listed):
        shown = expected if len(expected) <= 3 else expected[:2] + ["..", expected[-1]]
        raise HTTPException(422, f"{RECORD}: files must be those of the spec ({', '.join(shown)})")
    return listed


def _unpack(tar_path, folder, limit):
    """Extract a tar of flat regular files; returns their total size. Refuses anything
    else (folders, links, hard links, devices, sparse files, paths, dot names) and
    files that hold more than limit bytes in all, before a byte is written."""
    try:
        with tarfile.open(tar_path, "r:") as tar:
            members = tar.getmembers()
            if len(members) > MAX_FILES:
                raise HTTPException(422, f"body: at most {MAX_FILES} files")
            for m in members:
                # isreg() is true of sparse members too, whose blocks expand on extraction
                if m.type not in (tarfile.REGTYPE, tarfile.AREGTYPE) or m.issparse() \
                        or not NAME_RE.fullmatch(m.name):
                    raise HTTPException(422, f"body: {m.name[:80]!r} is not a plain file with a plain "
                                             "name (no folders, links, devices or sparse files)")
            total = sum(m.size for m in members)
            if total > limit:
                raise HTTPException(413, f"body: the files must hold at most {limit} bytes, got {total}")
            for m in members:
                with tar.extractfile(m) as src, open(folder / m.name, "xb") as dst:
                    shutil.copyfileobj(src, dst)
    except (tarfile.TarError, FileExistsError) as e:
        raise HTTPException(422, f"body: not a tar of the mask's files ({e})") from None
    if not (folder / RECORD).is_file():
        raise HTTPException(422, f"body: {RECORD} is missing")
    return total
