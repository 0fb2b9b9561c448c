"""Cache hits without the full path: finished answers of ready masks, kept in this
API process, and the keys of request bodies already parsed.

A ready mask is immutable, so its JSON answer changes only when its row in the job
store does (deleted, evicted, queued again for regeneration: each a new status or
`updated`). Every replica sees those changes in the shared store, so a kept answer is
served only after the store still gives the row's stamp (status, record sha256,
updated) it was made from. Evicting or cancelling on any replica therefore takes effect
on every other one at its next request.

Stamps are read in rounds (Stamps): the requests that arrive in one turn of the event
loop share one read of all their keys - one batch of HMGETs on the event loop with
`--broker`, one SQLite query in a thread without. A request is answered only from a
round that began after it arrived, so it never sees a row older than itself, and a
burst of hits costs one store round trip instead of one each.

What the stamp cannot show is a file changed on disk behind the store's back: one
request per mask and CHECK_S seconds takes the full path again (which stats the files
and hashes any that changed), and file downloads check their bytes every time.
"""
import asyncio
import threading
import time

CHECK_S = 1.0               # one hit per mask takes the full path this often
MAX_BYTES = 32 << 20        # kept answers, in all
MAX_BODIES = 4096           # parsed request bodies kept, each at most MAX_BODY bytes
MAX_BODY = 1024             # (a spec is about 100 B; padded ones are parsed each time)


def stamp(row):
    """What a ready answer depends on that can change while a key keeps its spec."""
    return row["status"], row["record_sha256"], row["updated"]


class Hits:
    """key -> (stamp, answer bytes, when checked); bounded, oldest out first. Lookups
    come from the event loop, stores from threads: writers take the lock."""

    def __init__(self, max_bytes=MAX_BYTES):
        self.max_bytes = max_bytes
        self.size = 0
        self._answers = {}
        self._bodies = {}      # request body bytes -> (spec, key)
        self._lock = threading.Lock()

    def answer(self, key):
        """(stamp, bytes) of a kept answer, or None: none kept, or its CHECK_S are over.
        Only the first caller after that gets None (and takes the full path, which keeps
        the answer anew); the clock restarts for the rest, so they do not all pile into
        the thread pool at once."""
        kept = self._answers.get(key)
        if kept is None:
            return None
        if time.monotonic() - kept[2] > CHECK_S:
            with self._lock:
                if self._answers.get(key) is kept:
                    self._answers[key] = (kept[0], kept[1], time.monotonic())
            return None
        return kept[0], kept[1]

    def keep(self, key, row_stamp, body):
        with self._lock:
            self._drop(key)
            if len(body) > self.max_bytes:
                return
            self._answers[key] = (row_stamp, body, time.monotonic())
            self.size += len(body)
            while self.size > self.max_bytes:
                self._drop(next(iter(self._answers)))

    def forget(self, key):
        with self._lock:
            self._drop(key)

    def _drop(self, key):
        kept = self._answers.pop(key, None)
        if kept is not None:
            self.size -= len(kept[1])

    def parsed(self, body):
        """(spec, key) of a request body parsed before, else None."""
        return self._bodies.get(body)

    def keep_parsed(self, body, parsed):
        if len(body) > MAX_BODY:
            return
        with self._lock:
            self._bodies[body] = parsed
            while len(self._bodies) > MAX_BODIES:
                del self._bodies[next(iter(self._bodies))]


class Stamps:
    """Stamps of keys, read in rounds by `read(keys) -> [stamp or None]` (async). A round
    leaves at the next turn of the event loop with every key asked for until then;
    rounds do not wait for each other, so a hit waits one store round trip."""

    def __init__(self, read):
        self.read = read
        self._waiting = {}        # key -> future of its stamp, for the next round

    async def get(self, key):
        future = self._waiting.get(key)
        if future is None:
            loop = asyncio.get_running_loop()
            future = self._waiting[key] = loop.create_future()
            if len(self._waiting) == 1:
                loop.call_soon(self._send)
        return await asyncio.shield(future)     # one waiter cancelled leaves the rest

    def _send(self):
        batch, self._waiting = self._waiting, {}
        asyncio.ensure_future(self._round(batch))

    async def _round(self, batch):
        try:
            stamps = await self.read(list(batch))
        except Exception as e:                  # each waiter raises it (503 if Redis is away)
            for future in batch.values():
                if not future.done():
                    future.set_exception(e)
                    future.exception()          # retrieved here too: no warning if all left
            return
        for future, s in zip(batch.values(), stamps):
            if not future.done():
                future.set_result(s)
