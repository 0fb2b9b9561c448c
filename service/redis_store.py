"""The job state in Redis: the same interface as store.Store (SQLite), for `stbn serve
--broker redis://...`, so that API replicas and workers on other machines share it.

Each mask is a hash {P}mask:KEY with the columns of the SQLite table; sorted sets index
it by status ({P}status:S, scored by creation time), by creation ({P}all) and, for ready
entries, by last use ({P}used, for LRU eviction); {P}ready_bytes counts the ready bytes.
Every change that reads before it writes is one Lua script, which Redis runs atomically:
that gives single flight and one owner per lease across any number of processes.
"""
import json
import time

from stbn.service.store import MAX_ATTEMPTS, STATUSES, QueueFull

PREFIX = "stbn:"
WORKER_TTL_S = 10.0    # a worker that has not said so for this long is not counted alive

# Shared by every script: ARGV[1] is the key prefix, ARGV[2] the mask key, ARGV[3] now.
_LIB = """
local P, key, now = ARGV[1], ARGV[2], tonumber(ARGV[3])
local h = P .. 'mask:' .. key
local function move(old, new)
  local created = redis.call('HGET', h, 'created')
  if old then redis.call('ZREM', P .. 'status:' .. old, key) end
  if old == 'ready' then
    redis.call('DECRBY', P .. 'ready_bytes', redis.call('HGET', h, 'bytes') or 0)
    redis.call('ZREM', P .. 'used', key)
  end
  redis.call('HSET', h, 'status', new, 'updated', now)
  redis.call('ZADD', P .. 'status:' .. new, created, key)
  if new == 'ready' then
    redis.call('INCRBY', P .. 'ready_bytes', redis.call('HGET', h, 'bytes') or 0)
    redis.call('ZADD', P .. 'used', redis.call('HGET', h, 'last_used'), key)
  end
end
local function drop(status)
  if status == 'ready' then
    redis.call('DECRBY', P .. 'ready_bytes', redis.call('HGET', h, 'bytes') or 0)
  end
  redis.call('ZREM', P .. 'status:' .. status, key)
  redis.call('ZREM', P .. 'all', key)
  redis.call('ZREM', P .. 'used', key)
  redis.call('DEL', h)
end
local status = redis.call('HGET', h, 'status')
local owned = status == 'running' and redis.call('HGET', h, 'owner') == ARGV[4]
"""

_SCRIPTS = {
    # ARGV[4] spec, ARGV[5] max_active -> 1 queued, 0 already active or ready, -1 full
    "submit": """
if status and status ~= 'failed' and status ~= 'cancelled' then return 0 end
local active = redis.call('ZCARD', P .. 'status:queued') + redis.call('ZCARD', P .. 'status:running')
if active >= tonumber(ARGV[5]) then return -1 end
if status then drop(status) end
redis.call('HSET', h, 'key', key, 'spec', ARGV[4], 'status', 'queued', 'progress', 0, 'attempts', 0,
           'bytes', 0, 'created', now, 'updated', now, 'last_used', now)
redis.call('ZADD', P .. 'all', now, key)
redis.call('ZADD', P .. 'status:queued', now, key)
return 1""",
    # ARGV[4] spec, ARGV[5] bytes, ARGV[6] record sha256
    "adopt": """
if status then return 0 end
redis.call('HSET', h, 'key', key, 'spec', ARGV[4], 'status', 'ready', 'progress', 1, 'attempts', 0,
           'bytes', ARGV[5], 'record_sha256', ARGV[6], 'created', now, 'updated', now, 'last_used', now)
redis.call('ZADD', P .. 'all', now, key)
redis.call('ZADD', P .. 'status:ready', now, key)
redis.call('INCRBY', P .. 'ready_bytes', ARGV[5])
redis.call('ZADD', P .. 'used', now, key)
return 1""",
    # ARGV[5] error ('' for none)
    "requeue": """
if status ~= 'ready' then return 0 end
move('ready', 'queued')
redis.call('HSET', h, 'progress', 0, 'attempts', 0, 'bytes', 0)
redis.call('HDEL', h, 'phase', 'owner', 'lease_until', 'record_sha256', 'error')
if ARGV[5] ~= '' then redis.call('HSET', h, 'error', ARGV[5]) end
return 1""",
    "cancel": """
if not status then return false end
if status == 'queued' or status == 'running' then
  move(status, 'cancelled')
  redis.call('HDEL', h, 'owner', 'lease_until')
end
return status""",
    # ARGV[5] the status the row must still have
    "forget": """
if status ~= ARGV[5] then return 0 end
drop(status)
return 1""",
    "touch": """
if not status then return 0 end
redis.call('HSET', h, 'last_used', now)
if status == 'ready' then redis.call('ZADD', P .. 'used', now, key) end
return 1""",
    # ARGV[5] idle_since
    "drop_idle": """
if status ~= 'ready' or tonumber(redis.call('HGET', h, 'last_used')) >= tonumber(ARGV[5]) then return 0 end
drop(status)
return 1""",
    # ARGV[4] owner, ARGV[5] lease_s, ARGV[6] max attempts -> {outcome, spec}
    "claim": """
if not status then return {'gone'} end
if status == 'running' and tonumber(redis.call('HGET', h, 'lease_until')) >= now then return {'busy'} end
if status ~= 'queued' and status ~= 'running' then return {status} end
local attempts = tonumber(redis.call('HGET', h, 'attempts'))
if attempts >= tonumber(ARGV[6]) then
  move(status, 'failed')
  redis.call('HDEL', h, 'owner', 'lease_until')
  redis.call('HSET', h, 'error', 'worker died ' .. ARGV[6] .. ' times on this job')
  return {'failed'}
end
move(status, 'running')
redis.call('HSET', h, 'owner', ARGV[4], 'lease_until', now + tonumber(ARGV[5]), 'attempts', attempts + 1)
redis.call('HDEL', h, 'error')
return {'claimed', redis.call('HGET', h, 'spec')}""",
    # ARGV[4] owner, ARGV[5] lease_s, ARGV[6] progress, ARGV[7] phase, ARGV[8] done, ARGV[9] total
    "heartbeat": """
if not owned then return 0 end
local progress = math.max(tonumber(redis.call('HGET', h, 'progress')), tonumber(ARGV[6]))
redis.call('HSET', h, 'lease_until', now + tonumber(ARGV[5]), 'progress', progress,
           'phase_done', ARGV[8], 'phase_total', ARGV[9], 'updated', now)
if ARGV[7] ~= '' then redis.call('HSET', h, 'phase', ARGV[7]) end
return 1""",
    # ARGV[4] owner, ARGV[5] bytes, ARGV[6] record sha256
    "finish": """
if not owned then return 0 end
redis.call('HSET', h, 'progress', 1, 'bytes', ARGV[5], 'record_sha256', ARGV[6], 'last_used', now)
redis.call('HDEL', h, 'phase', 'owner', 'lease_until')
move('running', 'ready')
return 1""",
    # ARGV[4] owner, ARGV[5] error
    "fail": """
if not owned then return 0 end
move('running', 'failed')
redis.call('HDEL', h, 'owner', 'lease_until')
redis.call('HSET', h, 'error', ARGV[5])
return 1""",
    # ARGV[4] owner
    "release": """
if not owned then return 0 end
move('running', 'queued')
redis.call('HDEL', h, 'owner', 'lease_until')
redis.call('HSET', h, 'attempts', math.max(tonumber(redis.call('HGET', h, 'attempts')) - 1, 0))
return 1""",
}

_FLOATS = ("progress", "lease_until", "created", "updated", "last_used")
_INTS = ("phase_done", "phase_total", "attempts", "bytes")
_COLUMNS = ("key", "spec", "status", "progress", "phase", "phase_done", "phase_total", "error",
            "owner", "lease_until", "attempts", "bytes", "record_sha256", "created", "updated", "last_used")


def _row(h):
    if not h:
        return None
    row = {c: h.get(c) for c in _COLUMNS}
    for c in _FLOATS:
        row[c] = float(row[c]) if row[c] is not None else None
    for c in _INTS:
        row[c] = int(row[c]) if row[c] is not None else None
    return row


class RedisStore:
    """store.Store's interface over one Redis database (thread-safe: redis-py pools)."""

    def __init__(self, url, prefix=PREFIX):
        import redis
        self.url, self.prefix = url, prefix
        self.r = redis.Redis.from_url(url, decode_responses=True, health_check_interval=30,
                                      socket_timeout=30, socket_connect_timeout=5)
        self._scripts = {name: self.r.register_script(_LIB + body) for name, body in _SCRIPTS.items()}
        self._aio = None        # (event loop, redis.asyncio client, idle connections) of astamps
        # Errors that mean "Redis is away for now" (the API answers 503): its own, and
        # Celery's (kombu) when a task cannot be sent.
        from kombu.exceptions import OperationalError
        self.unavailable = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError,
                            redis.exceptions.BusyLoadingError, OperationalError)

    def _run(self, name, key, *args):
        return self._scripts[name](args=[self.prefix, key, repr(time.time()), *args])

    def check(self):
        self.r.ping()

    # -- reading -------------------------------------------------------------------

    def get(self, key):
        return _row(self.r.hgetall(f"{self.prefix}mask:{key}"))

    def keys_starting(self, prefix):
        """store.Store.keys_starting: at most two keys that start with prefix (a scan)."""
        found = []
        for name in self.r.scan_iter(match=f"{self.prefix}mask:{prefix}*", count=1000):
            found.append(name[len(self.prefix) + 5:])
            if len(found) == 2:
                break
        return sorted(found)

    async def astamps(self, keys):
        """store.Store.stamps without blocking, for the event loop (service.hits): the
        HMGETs of a round sent together on a connection of its own, taken from a free
        list (redis-py's pipeline and pool cost a hit-sized round more than twice as
        much CPU). A connection that failed mid-round is closed, never reused."""
        client, idle = self._async()
        conn = idle.pop() if idle else client.connection_pool.make_connection()
        try:
            await conn.send_packed_command(conn.pack_commands(
                [("HMGET", f"{self.prefix}mask:{k}", "status", "record_sha256", "updated") for k in keys]))
            replies = [await conn.read_response() for _ in keys]
        except BaseException:
            await conn.disconnect()
            raise
        idle.append(conn)
        return [None if status is None else (status, sha, float(updated)) for status, sha, updated in replies]

    def _async(self):
        # redis.asyncio connections belong to the event loop that made them.
        import asyncio
        import redis.asyncio
        loop = asyncio.get_running_loop()
        if self._aio is None or self._aio[0] is not loop:
            self._aio = (loop, redis.asyncio.Redis.from_url(
                self.url, decode_responses=True, health_check_interval=30,
                socket_timeout=30, socket_connect_timeout=5), [])
        return self._aio[1:]

    def _rows(self, keys):
        pipe = self.r.pipeline(transaction=False)
        for k in keys:
            pipe.hgetall(f"{self.prefix}mask:{k}")
        return [r for r in map(_row, pipe.execute()) if r is not None]

    def list(self, offset, limit, status=None):
        index = f"{self.prefix}status:{status}" if status else f"{self.prefix}all"
        total = self.r.zcard(index)
        return total, self._rows(self.r.zrevrange(index, offset, offset + limit - 1))

    def counts(self):
        pipe = self.r.pipeline(transaction=False)
        for s in STATUSES:
            pipe.zcard(f"{self.prefix}status:{s}")
        pipe.get(f"{self.prefix}ready_bytes")
        *numbers, ready_bytes = pipe.execute()
        return dict(zip(STATUSES, numbers)), int(ready_bytes or 0)

    def live_keys(self):
        now = time.time()
        return {r["key"] for r in self._rows(self.r.zrange(f"{self.prefix}status:running", 0, -1))
                if r["status"] == "running" and (r["lease_until"] or 0) >= now}

    # -- API side ------------------------------------------------------------------

    def adopt(self, key, spec, nbytes, record_sha256):
        return self._run("adopt", key, json.dumps(spec), nbytes, record_sha256) == 1

    def submit(self, key, spec, max_active):
        if self._run("submit", key, json.dumps(spec), max_active) == -1:
            raise QueueFull()
        return self.get(key)

    def requeue(self, key, error=None):
        self._run("requeue", key, "", error or "")

    def cancel(self, key):
        return self._run("cancel", key) or None

    def forget(self, key, status):
        return self._run("forget", key, "", status) == 1

    def touch(self, key):
        self._run("touch", key)

    # -- worker side ---------------------------------------------------------------

    def claim_key(self, key, owner, lease_s):
        """Take the job of key: ('claimed', spec); ('busy', None) while another owner's
        lease is live; otherwise (its status or 'gone', None): nothing to do."""
        out = self._run("claim", key, owner, lease_s, MAX_ATTEMPTS)
        return (out[0], json.loads(out[1])) if out[0] == "claimed" else (out[0], None)

    def claim(self, owner, lease_s):
        """store.Store.claim: the oldest queued job, or a running one whose lease ran out."""
        now = time.time()
        candidates = self.r.zrange(f"{self.prefix}status:queued", 0, 0)
        candidates += [r["key"] for r in self._rows(self.r.zrange(f"{self.prefix}status:running", 0, -1))
                       if (r["lease_until"] or 0) < now]
        for key in candidates:
            outcome, spec = self.claim_key(key, owner, lease_s)
            if outcome == "claimed":
                return key, spec
        return None

    def heartbeat(self, key, owner, lease_s, progress, phase, done, total):
        return self._run("heartbeat", key, owner, lease_s, progress, phase or "", done, total) == 1

    def finish(self, key, owner, nbytes, record_sha256):
        return self._run("finish", key, owner, nbytes, record_sha256) == 1

    def fail(self, key, owner, error):
        self._run("fail", key, owner, error)

    def release(self, key, owner):
        self._run("release", key, owner)

    def log_generation(self, key, owner):
        gen = self.r.incr(f"{self.prefix}generation")
        pipe = self.r.pipeline()
        pipe.hset(f"{self.prefix}generation:{gen}", mapping={"key": key, "owner": owner, "started": time.time()})
        pipe.rpush(f"{self.prefix}generations:{key}", gen)
        pipe.execute()
        return gen

    def end_generation(self, gen_id, outcome):
        self.r.hset(f"{self.prefix}generation:{gen_id}", mapping={"finished": time.time(), "outcome": outcome})

    def generations(self, key):
        """How many generations of key were started (for tests and the bench)."""
        return self.r.llen(f"{self.prefix}generations:{key}")

    def drop_idle(self, key, idle_since):
        return self._run("drop_idle", key, "", idle_since) == 1

    def eviction_candidates(self, idle_since):
        keys = self.r.zrangebyscore(f"{self.prefix}used", "-inf", f"({idle_since!r}")
        return [{"key": r["key"], "bytes": r["bytes"], "last_used": r["last_used"]}
                for r in self._rows(keys) if r["status"] == "ready"]

    # -- workers -------------------------------------------------------------------

    def worker_seen(self, name):
        self.r.zadd(f"{self.prefix}workers", {name: time.time()})

    def last_worker_seen(self):
        """store.Store.last_worker_seen: when a `stbn worker` last announced itself, or None."""
        latest = self.r.zrevrange(f"{self.prefix}workers", 0, 0, withscores=True)
        return latest[0][1] if latest else None

    def workers_alive(self):
        now = time.time()
        self.r.zremrangebyscore(f"{self.prefix}workers", "-inf", now - 60 * WORKER_TTL_S)
        return self.r.zcount(f"{self.prefix}workers", now - WORKER_TTL_S, "+inf")

