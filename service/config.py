"""Settings of one `stbn serve` process, and the checks made before it starts."""
import ipaddress
import os
import pathlib
from dataclasses import dataclass, field

from stbn.spec import SpecError


class ConfigError(SpecError):
    """A setting that prevents starting; str() is one line naming it. A SpecError
    (bad input, one line), so the `stbn` command exits 2 with it."""

    def __init__(self, line):
        ValueError.__init__(self, line)
        self.field = line.partition(":")[0]


@dataclass(frozen=True)
class Config:
    cache_dir: pathlib.Path
    host: str = "127.0.0.1"
    port: int = 8000
    workers: int = 1
    max_bytes: int | None = None      # cache size for LRU eviction; None: unbounded
    tokens: frozenset = field(default_factory=frozenset)
    insecure: bool = False
    lease_s: float = 15.0             # a job (or a read) not renewed for this long is free
    max_voxels: int = 1 << 22
    max_sigma: float = 8.0
    max_iterations: int = 100_000
    max_queue: int = 256              # queued + running jobs
    max_body: int = 16 * 1024
    image_dir: pathlib.Path | None = None   # envmap images are read from here only
    client_timeout: float = 10.0      # a request must arrive whole within this (408)
    broker: str | None = None         # redis://HOST:PORT/DB: Celery jobs, state in Redis
    visibility_timeout: float = 3600.0   # a task unacknowledged this long is delivered again
    verify_uploads: int = 0           # make 1 in N uploaded masks again and compare; 0: never
    api_only: bool = False            # no workers here: another `stbn serve` on the cache runs the jobs

    def check(self):
        if self.workers < 0:
            raise ConfigError(f"--workers: must be >= 0, got {self.workers}")
        if self.api_only and self.broker:
            raise ConfigError("--api-only: with --broker no workers run here anyway (`stbn worker` runs the jobs)")
        if self.api_only and self.workers:
            raise ConfigError(f"--api-only: runs no workers here, so --workers must be 0 or left out, "
                              f"got {self.workers}")
        if self.workers == 0 and not self.api_only and not self.broker:    # its jobs would wait forever
            raise ConfigError("--workers: 0 runs no jobs; pass --api-only if another `stbn serve` "
                              "on the same --cache runs them")
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"--port: must be in [0, 65535], got {self.port}")
        if self.max_bytes is not None and self.max_bytes < 0:
            raise ConfigError(f"--cache-max-bytes: must be >= 0, got {self.max_bytes}")
        # Written so that nan fails each test. A lease must outlast a few heartbeats
        # (every lease/5 s, at least 0.2 s) and SQLite's pauses, or healthy jobs are lost.
        if not 1 <= self.lease_s <= 86400:
            raise ConfigError(f"--lease-seconds: must be in [1, 86400], got {self.lease_s:g}")
        if not 0 < self.max_sigma <= 1e6:
            raise ConfigError(f"--max-sigma: must be a number > 0, got {self.max_sigma:g}")
        for flag, value, lo in (("--max-queue", self.max_queue, 1), ("--max-voxels", self.max_voxels, 1),
                                ("--max-iterations", self.max_iterations, 0)):
            if value < lo:
                raise ConfigError(f"{flag}: must be >= {lo}, got {value}")
        if not 0.1 <= self.client_timeout <= 3600:      # also false for nan
            raise ConfigError(f"--client-timeout: must be in [0.1, 3600] seconds, got {self.client_timeout:g}")
        if not 0 <= self.verify_uploads <= 1_000_000:
            raise ConfigError(f"--verify-uploads: must be in [0, 1000000] (1 in N uploads; 0: never), "
                              f"got {self.verify_uploads}")
        check_broker(self.broker, self.visibility_timeout, self.lease_s)
        if self.image_dir is not None and not self.image_dir.is_dir():
            raise ConfigError(f"--image-dir: {self.image_dir} is not a folder")
        if not self.tokens and not self.insecure and not is_loopback(self.host):
            raise ConfigError(f"--host: {self.host} is reachable from other machines; set tokens "
                              "(STBN_TOKENS or --token-file) or pass --insecure")


def check_broker(broker, visibility_timeout, lease_s):
    """--broker is a Redis URL with a database number, and a task is not delivered
    again before a dead worker's lease has run out (ConfigError otherwise)."""
    if broker is None:
        return
    from urllib.parse import urlsplit
    url = urlsplit(broker)
    db = url.path.strip("/")
    try:
        url.port                       # raises ValueError unless a number in range
    except ValueError:
        db = "?"
    if url.scheme not in ("redis", "rediss") or not url.hostname or (db and not db.isdigit()):
        raise ConfigError(f"--broker: must be redis://HOST:PORT/DB (or rediss://), got {broker!r}")
    if not 2 * lease_s <= visibility_timeout <= 7 * 86400:
        raise ConfigError(f"--visibility-timeout: must be in [2 x --lease-seconds, 604800] seconds, "
                          f"got {visibility_timeout:g}")


def server_image(name, image_dir):
    """A client's `image` field as a clean name relative to image_dir (symbolic links
    resolved), or a SpecError if it is not one or leads outside. The server runs in
    image_dir (server.run), so this name is what its specs hold: it reads no other
    files on a client's behalf, and neither its specs nor its errors name a path."""
    from stbn.spec import SpecError
    if image_dir is None:
        raise SpecError("image", "this server reads no images (start it with --image-dir DIR)")
    if not isinstance(name, str) or not name:
        raise SpecError("image", "required: a file name inside the server's image folder")
    try:
        name.encode("utf-8")                     # lone surrogates cannot name a file
        ok = "\0" not in name and not os.path.isabs(name)
    except UnicodeEncodeError:
        ok = False
    if not ok:
        raise SpecError("image", "must be a file name relative to the server's image folder")
    root = os.path.realpath(image_dir)
    full = os.path.realpath(os.path.join(root, name))
    if os.path.commonpath([root, full]) != root:
        raise SpecError("image", "must name a file inside the server's image folder")
    return os.path.relpath(full, root)


def is_loopback(host):
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def load_tokens(token_file=None):
    """Tokens from STBN_TOKENS (comma or space separated) and a file (one per line, # comments)."""
    text = os.environ.get("STBN_TOKENS", "").replace(",", " ")
    tokens = set(text.split())
    if token_file:
        try:
            lines = pathlib.Path(token_file).read_text().splitlines()
        except OSError as e:
            raise ConfigError(f"--token-file: {e.strerror}: {token_file}") from None
        listed = {t.strip() for t in lines if t.strip() and not t.strip().startswith("#")}
        if not listed:      # running open because a file lost its tokens is never meant
            raise ConfigError(f"--token-file: {token_file} holds no tokens (only comments or blank lines)")
        tokens.update(listed)
    return frozenset(tokens)


def default_cache_dir(part="service"):
    """The user cache folder's part: $XDG_CACHE_HOME/stbn/PART or ~/.cache/stbn/PART on
    Linux (a relative XDG_CACHE_HOME is ignored, as the XDG spec says)."""
    import platformdirs
    base = pathlib.Path(platformdirs.user_cache_dir("stbn"))
    if not base.is_absolute():
        base = pathlib.Path.home() / ".cache" / "stbn"
    return base / part


BYTE_SUFFIXES = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def parse_bytes(text):
    """--cache-max-bytes: an integer of bytes, or with a K/M/G/T suffix (powers of 1024:
    1G = 2^30), optionally followed by B or iB."""
    import argparse
    t = str(text).strip().upper().removesuffix("IB").removesuffix("B")
    number, suffix = (t[:-1], t[-1]) if t[-1:] in ("K", "M", "G", "T") else (t, "")
    try:
        value = float(number) * BYTE_SUFFIXES[suffix]
    except ValueError:
        value = -1.0
    if not (number.isascii() and value >= 0 and value == value and value < 2 ** 63):
        raise argparse.ArgumentTypeError(f"must be bytes (an integer >= 0) or a number with K, M, G "
                                         f"or T (powers of 1024), got {text!r}")
    return int(value)

