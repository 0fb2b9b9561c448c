"""Routes of a ready mask's files: GET and HEAD with ETag, If-None-Match, Range and
If-Range. Only names listed in the mask's checked record are reachable, and no byte
is served before its file's sha256 has been checked."""
from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import Response, StreamingResponse

from stbn.service.cache import RECORD, Corrupt
from stbn.service.deps import Context, context

router = APIRouter()

IMMUTABLE = "public, max-age=31536000, immutable"
SMALL = 1 << 20                  # files (or ranges) up to this are sent from memory
CONTENT_TYPES = {"png": "image/png", "exr": "image/x-exr", "tif": "image/tiff",
                 "npy": "application/octet-stream", "json": "application/json"}


def _range(header, size, if_range=None, etag=None):
    """(start, end) of a single 'bytes=' range, None to send everything, or 'bad'.

    As RFC 9110 says: a Range that does not parse (bytes=10-5, several ranges) is
    ignored, and so is any Range under an If-Range that is not our (strong) ETag."""
    if not header or not header.startswith("bytes=") or "," in header:
        return None
    if if_range is not None and if_range.strip() != etag:
        return None
    first, _, last = header[6:].strip().partition("-")
    try:
        if first == "":
            start, end = max(0, size - int(last)), size - 1
        else:
            start, end = int(first), min(int(last), size - 1) if last else size - 1
            if last and int(last) < start:
                return None
    except ValueError:
        return None
    return (start, end) if 0 <= start <= end and start < size else "bad"


def _chunks(f, start, length, check):
    """The bytes [start, start + length) of f; check(f) runs before the last block.
    A plain generator: Starlette reads it in its thread pool."""
    try:
        f.seek(start)
        while length > 0:
            block = f.read(min(length, 1 << 20))
            length -= len(block)
            if length == 0 or not block:
                check(f)
                if not block:
                    break
            yield block
    finally:
        f.close()


@router.get("/masks/{key}/files/{name}", summary="A file of a ready mask (ETag, Range)")
def get_file(key: str, name: str, request: Request, ctx: Context = Depends(context)):
    return serve_file(ctx, key, name, request)


@router.head("/masks/{key}/files/{name}", include_in_schema=False)
def head_file(key: str, name: str, request: Request, ctx: Context = Depends(context)):
    return serve_file(ctx, key, name, request, body=False)


def serve_file(ctx, key, name, request, body=True):
    row = ctx.lookup(key)
    if row["status"] != "ready":
        raise HTTPException(404, f"name: mask {key} is {row['status']}; files appear when it is ready")
    try:
        record = ctx.cache.record(key, row["record_sha256"])
        expected = {f["name"]: f["sha256"] for f in record["files"]}
        expected[RECORD] = row["record_sha256"]
        if name not in expected:     # only names from the record: nothing else is reachable
            raise HTTPException(404, f"name: no file {name!r} in mask {key}")
        f = ctx.cache.open_file(key, name, expected[name])
    except Corrupt as e:
        ctx.regenerate(key, e)
        raise HTTPException(503, f"name: {e}; the mask is being made again", {"Retry-After": "2"}) from None
    ctx.touch(key)
    etag = f'"{expected[name]}"'
    # mask.json holds run facts (timings) that a regeneration changes: revalidate it.
    headers = {"ETag": etag, "Cache-Control": "no-cache" if name == RECORD else IMMUTABLE,
               "Accept-Ranges": "bytes"}
    media = CONTENT_TYPES.get(name.rpartition(".")[2], "application/octet-stream")
    match = request.headers.get("if-none-match")
    if match and (match.strip() == "*" or etag in [t.strip().removeprefix("W/") for t in match.split(",")]):
        f.close()
        return Response(status_code=304, headers=headers)
    size = f.seek(0, 2)
    span = _range(request.headers.get("range"), size, request.headers.get("if-range"), etag)
    if span == "bad":
        f.close()
        raise HTTPException(416, f"range: must lie within the {size} bytes of {name}",
                            {**headers, "Content-Range": f"bytes */{size}"})
    start, end = span or (0, size - 1)
    length = end - start + 1 if size else 0
    if span:
        headers["Content-Range"] = f"bytes {start}-{end}/{size}"
    headers["Content-Length"] = str(length)
    status = 206 if span else 200
    if not body:
        f.close()
        return Response(status_code=status, headers=headers, media_type=media)

    def check(f):
        # Before the last block leaves: had the file changed since its sha256 was
        # checked, the client gets a cut-off body, never a 200 that fails its ETag.
        # (Evicted meanwhile is not changed: the open file still holds those bytes.)
        if not ctx.cache.unchanged(f):
            ctx.regenerate(key, f"{name} changed while it was sent")
            raise Corrupt(f"{name} changed while it was sent")
    if length <= SMALL:          # most frames: one read here, no thread hop per block
        try:
            f.seek(start)
            data = f.read(length)
            check(f)
        except Corrupt as e:
            raise HTTPException(503, f"name: {e}; the mask is being made again", {"Retry-After": "2"}) from None
        finally:
            f.close()
        return Response(data, status_code=status, headers=headers, media_type=media)
    return StreamingResponse(_chunks(f, start, length, check), status_code=status,
                             media_type=media, headers=headers)
