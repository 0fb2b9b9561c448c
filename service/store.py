"""The embedded job queue and cache index: one SQLite file inside the cache directory.

Every process that shares the cache directory (API threads, workers, a second
`stbn serve`) opens the same file. Claims and state changes run in BEGIN IMMEDIATE
transactions, so one key has at most one owner; a claim is a lease that the owner's
heartbeat renews, and a lease that runs out (the owner was killed) is claimed again.
"""
import errno
import json
import sqlite3
import threading
import time

ACTIVE = ("queued", "running")
STATUSES = ("queued", "running", "ready", "failed", "cancelled")
MAX_ATTEMPTS = 3       # a job that keeps killing its worker fails instead of looping

SCHEMA = """
CREATE TABLE IF NOT EXISTS masks (
    key TEXT PRIMARY KEY,
    spec TEXT NOT NULL,
    status TEXT NOT NULL,
    progress REAL NOT NULL DEFAULT 0,
    phase TEXT, phase_done INTEGER, phase_total INTEGER,
    error TEXT,
    owner TEXT, lease_until REAL,
    attempts INTEGER NOT NULL DEFAULT 0,
    bytes INTEGER NOT NULL DEFAULT 0,
    record_sha256 TEXT,
    created REAL NOT NULL, updated REAL NOT NULL, last_used REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS masks_by_status ON masks (status, created);
CREATE TABLE IF NOT EXISTS generations (
    id INTEGER PRIMARY KEY, key TEXT NOT NULL, owner TEXT NOT NULL,
    started REAL NOT NULL, finished REAL, outcome TEXT
);
CREATE TABLE IF NOT EXISTS workers (name TEXT PRIMARY KEY, seen REAL NOT NULL);
"""
WORKERS_KEPT_S = 86400.0   # rows of workers silent this long are dropped


def storage_full(e):
    """Whether an error says the disk (or a quota) is full: nobody's fault, try later."""
    if isinstance(e, OSError):
        return e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG) or "No space left" in str(e)
    return isinstance(e, sqlite3.OperationalError) and "full" in str(e)


class QueueFull(Exception):
    """No room for another active job."""


class Store:
    """The masks table: one row per key, from queued to ready (or failed, cancelled)."""

    def __init__(self, path):
        self.path = str(path)
        self._local = threading.local()
        self._db().executescript(SCHEMA)

    def _db(self):
        db = getattr(self._local, "db", None)
        if db is None:
            db = sqlite3.connect(self.path, timeout=30, isolation_level=None)
            db.row_factory = sqlite3.Row
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=NORMAL")
            self._local.db = db
        return db

    def _tx(self):
        return _Transaction(self._db())

    def check(self):
        """Raise sqlite3.DatabaseError unless the file is a sound database."""
        result = self._db().execute("PRAGMA quick_check").fetchone()[0]
        if result != "ok":
            raise sqlite3.DatabaseError(result)

    # -- reading -------------------------------------------------------------------

    def get(self, key):
        row = self._db().execute("SELECT * FROM masks WHERE key = ?", (key,)).fetchone()
        return dict(row) if row else None

    def keys_starting(self, prefix):
        """At most two keys that start with prefix (lower-case hex)."""
        return [r[0] for r in self._db().execute(
            "SELECT key FROM masks WHERE key >= ? AND key < ? ORDER BY key LIMIT 2", (prefix, prefix + "g"))]

    def stamps(self, keys):
        """[(status, record_sha256, updated) or None] of keys: service.hits checks them."""
        marks = ",".join("?" * len(keys))
        found = {r[0]: tuple(r[1:]) for r in self._db().execute(
            f"SELECT key, status, record_sha256, updated FROM masks WHERE key IN ({marks})", keys)}
        return [found.get(k) for k in keys]

    def list(self, offset, limit, status=None):
        where, args = ("WHERE status = ?", [status]) if status else ("", [])
        db = self._db()
        total = db.execute(f"SELECT COUNT(*) FROM masks {where}", args).fetchone()[0]
        rows = db.execute(f"SELECT * FROM masks {where} ORDER BY created DESC, key "
                          "LIMIT ? OFFSET ?", args + [limit, offset]).fetchall()
        return total, [dict(r) for r in rows]

    def counts(self):
        rows = self._db().execute("SELECT status, COUNT(*), SUM(bytes) FROM masks GROUP BY status")
        out = {s: 0 for s in STATUSES}
        cache_bytes = 0
        for status, n, b in rows:
            out[status] = n
            cache_bytes += (b or 0) if status == "ready" else 0
        return out, cache_bytes

    def live_keys(self):
        """Keys of running jobs whose owner's lease has not run out."""
        return {r[0] for r in self._db().execute(
            "SELECT key FROM masks WHERE status = 'running' AND lease_until >= ?", (time.time(),))}

    # -- API side ------------------------------------------------------------------

    def adopt(self, key, spec, nbytes, record_sha256):
        """A ready row for an entry found on disk without one; False if a row exists."""
        now = time.time()
        with self._tx() as db:
            return db.execute("INSERT OR IGNORE INTO masks (key, spec, status, progress, bytes, record_sha256, "
                              "created, updated, last_used) VALUES (?, ?, 'ready', 1, ?, ?, ?, ?, ?)",
                              (key, json.dumps(spec), nbytes, record_sha256, now, now, now)).rowcount > 0

    def submit(self, key, spec, max_active):
        """Queue key unless a job for it is active or ready (single flight).

        Returns the row. A failed or cancelled job is queued again. Raises QueueFull.
        """
        now = time.time()
        with self._tx() as db:
            row = db.execute("SELECT status FROM masks WHERE key = ?", (key,)).fetchone()
            if row is None or row["status"] in ("failed", "cancelled"):
                active = db.execute("SELECT COUNT(*) FROM masks WHERE status IN ('queued', 'running')"
                                    ).fetchone()[0]
                if active >= max_active:
                    raise QueueFull()
                db.execute("INSERT OR REPLACE INTO masks (key, spec, status, created, updated, last_used) "
                           "VALUES (?, ?, 'queued', ?, ?, ?)", (key, json.dumps(spec), now, now, now))
        return self.get(key)

    def requeue(self, key, error=None):
        """A ready entry whose files are gone or corrupt: make it again."""
        now = time.time()
        with self._tx() as db:
            db.execute("UPDATE masks SET status = 'queued', progress = 0, phase = NULL, owner = NULL, "
                       "lease_until = NULL, attempts = 0, bytes = 0, record_sha256 = NULL, error = ?, "
                       "updated = ? WHERE key = ? AND status = 'ready'", (error, now, key))

    def cancel(self, key):
        """Cancel an active job; returns the status it had (None if no such key)."""
        with self._tx() as db:
            row = db.execute("SELECT status FROM masks WHERE key = ?", (key,)).fetchone()
            if row is None:
                return None
            if row["status"] in ACTIVE:
                db.execute("UPDATE masks SET status = 'cancelled', owner = NULL, lease_until = NULL, "
                           "updated = ? WHERE key = ?", (time.time(), key))
            return row["status"]

    def forget(self, key, status):
        """Drop the row of key if it still has this status; True if dropped."""
        with self._tx() as db:
            return db.execute("DELETE FROM masks WHERE key = ? AND status = ?", (key, status)).rowcount > 0

    def touch(self, key):
        self._db().execute("UPDATE masks SET last_used = ? WHERE key = ?", (time.time(), key))

    # -- worker side ---------------------------------------------------------------

    def claim(self, owner, lease_s):
        """The oldest queued job, or a running one whose lease ran out, now owned by owner."""
        now = time.time()
        pick = ("SELECT key, spec, attempts FROM masks WHERE status = 'queued' "
                "OR (status = 'running' AND lease_until < ?) ORDER BY created LIMIT 1")
        if self._db().execute(pick, (now,)).fetchone() is None:
            return None                # idle polls take no write lock
        with self._tx() as db:
            row = db.execute(pick, (now,)).fetchone()
            if row is None:
                return None
            if row["attempts"] >= MAX_ATTEMPTS:
                db.execute("UPDATE masks SET status = 'failed', owner = NULL, error = ?, updated = ? "
                           "WHERE key = ?", (f"worker died {MAX_ATTEMPTS} times on this job", now, row["key"]))
                return None
            db.execute("UPDATE masks SET status = 'running', owner = ?, lease_until = ?, "
                       "attempts = attempts + 1, error = NULL, updated = ? WHERE key = ?",
                       (owner, now + lease_s, now, row["key"]))
        return row["key"], json.loads(row["spec"])

    def heartbeat(self, key, owner, lease_s, progress, phase, done, total):
        """Renew the lease and store progress (never lower); False if the job was lost."""
        now = time.time()
        with self._tx() as db:
            return db.execute("UPDATE masks SET lease_until = ?, progress = MAX(progress, ?), phase = ?, "
                              "phase_done = ?, phase_total = ?, updated = ? "
                              "WHERE key = ? AND owner = ? AND status = 'running'",
                              (now + lease_s, progress, phase, done, total, now, key, owner)).rowcount > 0

    def finish(self, key, owner, nbytes, record_sha256):
        """Mark ready; False if the job was lost meanwhile (cancelled or taken over)."""
        now = time.time()
        with self._tx() as db:
            return db.execute("UPDATE masks SET status = 'ready', progress = 1, phase = NULL, owner = NULL, "
                              "lease_until = NULL, bytes = ?, record_sha256 = ?, updated = ?, "
                              "last_used = ? WHERE key = ? AND owner = ? AND status = 'running'",
                              (nbytes, record_sha256, now, now, key, owner)).rowcount > 0

    def fail(self, key, owner, error):
        with self._tx() as db:
            db.execute("UPDATE masks SET status = 'failed', owner = NULL, lease_until = NULL, error = ?, "
                       "updated = ? WHERE key = ? AND owner = ? AND status = 'running'",
                       (error, time.time(), key, owner))

    def release(self, key, owner):
        """Give a job back to the queue (the worker is stopping)."""
        with self._tx() as db:
            db.execute("UPDATE masks SET status = 'queued', owner = NULL, lease_until = NULL, "
                       "attempts = MAX(attempts - 1, 0), updated = ? "
                       "WHERE key = ? AND owner = ? AND status = 'running'", (time.time(), key, owner))

    def log_generation(self, key, owner):
        cur = self._db().execute("INSERT INTO generations (key, owner, started) VALUES (?, ?, ?)",
                                 (key, owner, time.time()))
        return cur.lastrowid

    def end_generation(self, gen_id, outcome):
        self._db().execute("UPDATE generations SET finished = ?, outcome = ? WHERE id = ?",
                           (time.time(), outcome, gen_id))

    # -- workers -------------------------------------------------------------------

    def worker_seen(self, name):
        """name (a `stbn serve` with live worker processes) runs jobs on this cache now."""
        now = time.time()
        with self._tx() as db:
            db.execute("INSERT OR REPLACE INTO workers (name, seen) VALUES (?, ?)", (name, now))
            db.execute("DELETE FROM workers WHERE seen < ?", (now - WORKERS_KEPT_S,))

    def last_worker_seen(self):
        """When any worker on this cache last said it runs jobs (time.time()), or None."""
        return self._db().execute("SELECT MAX(seen) FROM workers").fetchone()[0]

    def drop_idle(self, key, idle_since):
        """Drop a ready row not used since idle_since (eviction); True if dropped."""
        with self._tx() as db:
            return db.execute("DELETE FROM masks WHERE key = ? AND status = 'ready' AND last_used < ?",
                              (key, idle_since)).rowcount > 0

    def eviction_candidates(self, idle_since):
        """Ready entries, least recently used first, not used since idle_since."""
        return [dict(r) for r in self._db().execute(
            "SELECT key, bytes, last_used FROM masks WHERE status = 'ready' AND last_used < ? "
            "ORDER BY last_used",
            (idle_since,))]


class _Transaction:
    """BEGIN IMMEDIATE ... COMMIT (ROLLBACK on error): writers queue up, readers don't wait."""

    def __init__(self, db):
        self.db = db

    def __enter__(self):
        self.db.execute("BEGIN IMMEDIATE")
        return self.db

    def __exit__(self, exc_type, exc, tb):
        self.db.execute("COMMIT" if exc_type is None else "ROLLBACK")
        return False
