"""The client commands of the service: `stbn request/status/fetch/cancel`
(`stbn serve` is stbn.service.command).

Client exit codes: 0 ok, 1 the job failed or was cancelled (or the server failed),
2 bad usage or input (the server's one line), 3 the server cannot be reached.
"""
import hashlib
import json
import os
import pathlib
import shutil
import sys
import time

from stbn import spec as specs
from stbn.kinds import KINDS, PURPOSES
from stbn.client.common import ProgressBar, UsageError, add_spec_flags, check_output, flag_error, spec_from_args

DEFAULT_SERVER = "http://127.0.0.1:8000"


class JobEnded(Exception):
    """The job failed or was cancelled, or the server failed: exit code 1."""


def _origin(url):
    """(scheme, host, port) of an httpx.URL, default ports filled in."""
    return url.scheme, url.host, url.port or {"http": 80, "https": 443}.get(url.scheme)


def _client(args):
    import httpx

    class ServerToken(httpx.Auth):
        """The bearer token goes to the --server origin only: a server may list files
        on other origins (files[].url), and those must not learn the token."""

        def __init__(self, token, server):
            self.token, self.origin = token, _origin(httpx.URL(server))

        def auth_flow(self, request):
            if _origin(request.url) == self.origin:
                request.headers["Authorization"] = f"Bearer {self.token}"
            yield request

    server = args.server.rstrip("/")
    auth = ServerToken(args.token, server) if args.token else None
    return httpx.Client(base_url=server, auth=auth, timeout=60.0)


def _retry_after(response, default=1.0):
    try:
        return min(10.0, max(0.1, float(response.headers.get("retry-after", default))))
    except ValueError:
        return default


def _check(response):
    """The JSON body of a good answer; the server's line as the right exception otherwise."""
    if response.status_code < 400:
        return response.json() if response.content else {}
    try:
        detail = response.json().get("detail", response.text)
    except ValueError:
        detail = response.text.strip() or response.reason_phrase
    if response.status_code < 500:
        raise UsageError(detail)
    raise JobEnded(f"server: {response.status_code} {detail}")


def _wait(client, send, deadline, bar):
    """send() the first request, then poll until the mask is ready, honouring Retry-After."""
    while True:
        response = send()
        if response.status_code != 503:            # 503: queue full, send again later
            body = _check(response)
            if body["status"] == "ready":
                return body
            if body["status"] in ("failed", "cancelled"):
                raise JobEnded(f"{body['key']}: {body['status']}: {body.get('error') or 'no error text'}")
            if body.get("phase"):
                bar(body["phase"], body.get("phase_done") or 0, body.get("phase_total") or 0)
            send = lambda key=body["key"]: client.get(f"/masks/{key}")  # noqa: E731
        pause = _retry_after(response)
        if time.monotonic() + pause > deadline:
            raise JobEnded("timeout: the mask was not ready in time (raise --timeout)")
        time.sleep(pause)


def _safe_name(name):
    if not name or name != pathlib.PurePath(name).name or name.startswith("."):
        raise JobEnded(f"server: refusing file name {name!r}")
    return name


def download(client, resource, out_dir):
    """All files of a ready mask into out_dir, each checked against its sha256, published whole."""
    from stbn import masks
    staging = masks.staging_dir(out_dir)
    try:
        for f in resource["files"]:
            h, size = hashlib.sha256(), 0
            with client.stream("GET", f["url"]) as r, open(staging / _safe_name(f["name"]), "wb") as out:
                if r.status_code != 200:
                    r.read()
                    _check(r)
                    raise JobEnded(f"server: {r.status_code} for {f['name']}")
                for block in r.iter_bytes():
                    h.update(block)
                    size += len(block)
                    out.write(block)
            if h.hexdigest() != f["sha256"] or size != f["bytes"]:
                raise JobEnded(f"{f['name']}: downloaded bytes do not match their sha256")
        masks.publish(staging, out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return len(resource["files"])


def _get_and_wait(client, args, send):
    check_output(args.output)
    bar = ProgressBar(enabled=not args.quiet)
    try:
        return _wait(client, send, time.monotonic() + args.timeout, bar)
    finally:
        bar.close()


def _finish(client, args, resource):
    n = download(client, resource, args.output)
    print(f"wrote {n} file(s) to {args.output}", file=sys.stderr)
    print(resource["key"])
    return 0


def _cmd_request(client, args):
    raw = spec_from_args(args.kind, args)
    if args.kind != "envmap":                 # its image is a file on the server, checked there
        try:                                  # same one-line errors as generate, before any I/O
            specs.normalize(raw)
        except specs.SpecError as e:
            raise flag_error(e, args.kind) from None
    return _finish(client, args, _get_and_wait(client, args, lambda: client.post("/masks", json=raw)))


def _cmd_fetch(client, args):
    return _finish(client, args, _get_and_wait(client, args, lambda: client.get(f"/masks/{args.key}")))


def _cmd_status(client, args):
    body = _check(client.get(f"/masks/{args.key}"))
    json.dump(body, sys.stdout, indent=2)
    print()
    return 1 if body["status"] in ("failed", "cancelled") else 0


def _cmd_cancel(client, args):
    r = client.delete(f"/masks/{args.key}")
    body = _check(r)
    print(f"{args.key}: {body.get('status', 'evicted')}")
    return 0


def _remote(command):
    """Run a client command; map failures to the exit codes above."""
    def run(args):
        import httpx
        try:
            url = httpx.URL(args.server)
        except httpx.InvalidURL:
            url = None
        if url is None or url.scheme not in ("http", "https") or not url.host:
            raise UsageError(f"server: must be an http:// or https:// URL, got {args.server!r}")
        try:
            with _client(args) as client:
                return command(client, args)
        except httpx.TransportError as e:
            print(f"stbn: error: server: cannot reach {args.server} ({type(e).__name__}: {e})",
                  file=sys.stderr)
            return 3
        except JobEnded as e:
            print(f"stbn: failed: {e}", file=sys.stderr)
            return 1
    return run


def _client_flags(p):
    p.add_argument("--server", default=os.environ.get("STBN_SERVER", DEFAULT_SERVER),
                   help=f"service URL (default $STBN_SERVER or {DEFAULT_SERVER})")
    p.add_argument("--token", default=os.environ.get("STBN_TOKEN"),
                   help="bearer token for POST and DELETE (default $STBN_TOKEN)")


def _wait_flags(p):
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--timeout", type=float, default=3600.0, help="seconds to wait for the mask")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def register(sub):
    """Add serve, request, status, fetch and cancel to the `stbn` subcommands."""
    from stbn.service import command     # serve lives with the service
    command.register(sub)

    req = sub.add_parser("request", help="get a mask from a service (made there once, then cached)")
    kinds = req.add_subparsers(dest="kind", required=True, parser_class=type(req))
    for kind in KINDS:
        p = kinds.add_parser(kind, help=PURPOSES[kind], description=PURPOSES[kind])
        add_spec_flags(p, kind)
        _client_flags(p)
        _wait_flags(p)
        p.set_defaults(func=_remote(_cmd_request))

    for name, helptext, func, wait in (
            ("status", "show a mask's status, progress and files", _cmd_status, False),
            ("fetch", "download a mask (waiting until it is ready)", _cmd_fetch, True),
            ("cancel", "cancel a job, or evict a mask from the cache", _cmd_cancel, False)):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("key", help="the mask's key (64 hex digits)")
        _client_flags(p)
        if wait:
            _wait_flags(p)
        p.set_defaults(func=_remote(func))
