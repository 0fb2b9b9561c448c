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


class Busy(JobEnded):
    """503: the server asks to try again after retry_after seconds (a queue that is
    full, a file found corrupt and being made again)."""

    def __init__(self, line, retry_after):
        super().__init__(line)
        self.retry_after = retry_after


class Evicted(JobEnded):
    """A file of a mask listed as ready was gone when asked for (evicted meanwhile)."""


class TimedOut(JobEnded):
    """--timeout ran out while the job of key (None before the first answer) went on."""

    def __init__(self, key):
        super().__init__(f"timeout: {key or 'the mask'} was not ready in time (raise --timeout"
                         + (f", or `stbn fetch {key}` later)" if key else ")"))
        self.key = key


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
    if response.status_code == 503:
        raise Busy(f"server: 503 {detail}", _retry_after(response))
    raise JobEnded(f"server: {response.status_code} {detail}")


def _wait(client, send, deadline, bar):
    """send() the first request, then poll until the mask is ready, honouring Retry-After."""
    key = None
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
            key = body["key"]
            send = lambda: client.get(f"/masks/{key}")  # noqa: E731
        pause = _retry_after(response)
        if time.monotonic() + pause > deadline:
            raise TimedOut(key)
        time.sleep(pause)


def _safe_name(name):
    if not name or name != pathlib.PurePath(name).name or name.startswith("."):
        raise JobEnded(f"server: refusing file name {name!r}")
    return name


def download(client, resource, out_dir):
    """All files of a ready mask into out_dir, each checked against its sha256, published
    whole. A body cut off midway (the server found the file changed, or the connection
    broke) fails with one line, and nothing is written."""
    import httpx
    from stbn import masks
    staging = masks.staging_dir(out_dir)
    try:
        for f in resource["files"]:
            h, size = hashlib.sha256(), 0
            with client.stream("GET", f["url"]) as r, open(staging / _safe_name(f["name"]), "wb") as out:
                if r.status_code != 200:
                    r.read()
                    if r.status_code == 404:
                        raise Evicted(f"{f['name']}: no longer on the server (evicted meanwhile)")
                    _check(r)
                    raise JobEnded(f"server: {r.status_code} for {f['name']}")
                try:
                    for block in r.iter_bytes():
                        h.update(block)
                        size += len(block)
                        out.write(block)
                except httpx.TransportError as e:
                    raise JobEnded(f"{f['name']}: the download was cut off after {size} of "
                                   f"{f['bytes']} bytes ({type(e).__name__}); nothing was written, "
                                   "try again") from None
            if h.hexdigest() != f["sha256"] or size != f["bytes"]:
                raise JobEnded(f"{f['name']}: downloaded bytes do not match their sha256")
        masks.publish(staging, out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return len(resource["files"])


def fetch(client, send, deadline, bar, out_dir):
    """(the resource, files written): wait for the mask (send() asks first) and download
    it into out_dir, before the deadline. A 503 on a file (found corrupt there, being
    made again) is waited out and the mask asked for again; a mask evicted between two
    of its files is asked for again with a POST of its spec, which makes it anew. A
    download cut short writes nothing (download)."""
    while True:
        resource = _wait(client, send, deadline, bar)
        try:
            return resource, download(client, resource, out_dir)
        except Busy as e:
            pause = e.retry_after
            send = lambda: client.get(f"/masks/{resource['key']}")  # noqa: E731
        except Evicted:
            pause = 0.5             # a server that lists files it then denies is not polled hot
            send = lambda: client.post("/masks", json=resource["spec"])  # noqa: E731
        if time.monotonic() + pause > deadline:
            raise TimedOut(resource["key"]) from None
        time.sleep(pause)


def _get(client, args, send):
    """fetch() into args.output within --timeout; on a timeout the key is printed for
    `stbn fetch`."""
    check_output(args.output)
    bar = ProgressBar(enabled=not args.quiet)
    deadline = time.monotonic() + args.timeout
    try:
        resource, n = fetch(client, send, deadline, bar, args.output)
    except TimedOut as e:
        if e.key:
            print(e.key)
        raise
    finally:
        bar.close()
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
    return _get(client, args, lambda: client.post("/masks", json=raw))


def _cmd_fetch(client, args):
    return _get(client, args, lambda: client.get(f"/masks/{args.key}"))


def _cmd_status(client, args):
    body = _check(client.get(f"/masks/{args.key}"))
    if args.json:
        json.dump(body, sys.stdout, indent=2)
        print()
    else:
        print("\n".join(summary(body)))
    return 1 if body["status"] in ("failed", "cancelled") else 0


def _ago(seconds):
    for unit, size in (("d", 86400), ("h", 3600), ("min", 60)):
        if seconds >= size:
            return f"{seconds / size:.0f} {unit} ago"
    return f"{max(seconds, 0):.0f} s ago"


def summary(body):
    """The lines of `stbn status`: the key, then state, mask, age and files."""
    spec, now = body["spec"], time.time()
    state = body["status"] + ("" if body["status"] == "ready" else f" {100 * body['progress']:.0f}%")
    if body.get("phase"):
        state += f" ({body['phase']} {body.get('phase_done') or 0}/{body.get('phase_total') or 0})"
    lines = [body["key"], f"state   {state}",
             f"mask    {spec.get('kind')} {'x'.join(map(str, spec.get('size', [])))} "
             f"{spec.get('format', '')}".rstrip(),
             f"age     made {_ago(now - body['created'])}, changed {_ago(now - body['updated'])}"]
    if body["files"]:
        names = ", ".join(f["name"] for f in body["files"][:4]) + (", ..." if len(body["files"]) > 4 else "")
        lines.append(f"files   {len(body['files'])} ({sum(f['bytes'] for f in body['files'])} bytes): {names}")
    if body.get("error"):
        lines.append(f"error   {body['error']}")
    return lines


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
        if url.port is not None and not 1 <= url.port <= 65535:   # httpx takes any number
            raise UsageError(f"server: the port must be in [1, 65535], got {args.server!r}")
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
        p.add_argument("key", help="the mask's key: 64 hex digits"
                       + ("" if name == "cancel" else ", or the first 16 (as generate --report and the gallery show)"))
        _client_flags(p)
        if wait:
            _wait_flags(p)
        if name == "status":
            p.add_argument("--json", action="store_true", help="print the whole record as JSON")
        p.set_defaults(func=_remote(func))
