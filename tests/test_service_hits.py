"""The cache-hit path (service.hits): kept answers of ready masks are served only while
the store's row is unchanged, the same bytes as the full path, and never after an
evict on another service that shares the cache."""
import asyncio
import time

import pytest

from conftest import Service
from test_service import TINY, check_files

from stbn.service.hits import CHECK_S, Hits, Stamps
from stbn.service.store import Store
from stbn.spec import normalize, spec_key


def test_a_round_begins_after_each_request_it_answers(tmp_path):
    store = Store(tmp_path / "queue.sqlite3")
    spec = normalize(TINY)
    key = spec_key(spec)
    assert store.adopt(key, spec, 10, "ab" * 32)
    rounds, answer = [], asyncio.Event()

    async def read(keys):            # reads at once; the answer arrives later
        rounds.append(list(keys))
        got = store.stamps(keys)
        await answer.wait()
        return got

    async def main():
        stamps = Stamps(read)
        early = [asyncio.ensure_future(stamps.get(key)) for _ in range(5)]
        await asyncio.sleep(0.01)                  # round 1 is out, its row read
        assert rounds == [[key]]
        assert store.forget(key, "ready")          # evicted before the late request
        late = asyncio.ensure_future(stamps.get(key))
        await asyncio.sleep(0.01)
        answer.set()
        return await asyncio.gather(*early), await late

    early, late = asyncio.run(main())
    assert rounds == [[key], [key]]                # five requests, one read; then the late one
    assert all(s == ("ready", "ab" * 32, early[0][2]) for s in early)
    assert late is None                            # not the row of round 1


def test_a_failed_round_fails_its_waiters_and_the_next_one_reads_again(tmp_path):
    store = Store(tmp_path / "queue.sqlite3")
    calls = []

    async def read(keys):
        calls.append(keys)
        if len(calls) == 1:
            raise ConnectionError("store away")
        return store.stamps(keys)

    async def main():
        stamps = Stamps(read)
        try:
            await stamps.get("0" * 64)
        except ConnectionError as e:
            first = str(e)
        return first, await stamps.get("0" * 64)

    assert asyncio.run(main()) == ("store away", None)


def test_kept_answers_are_bounded_and_dropped_oldest_first():
    hits = Hits(max_bytes=100)
    hits.keep("a", ("ready", "x", 1.0), b"a" * 60)
    hits.keep("b", ("ready", "y", 1.0), b"b" * 30)
    assert hits.answer("a") == (("ready", "x", 1.0), b"a" * 60)
    hits.keep("c", ("ready", "z", 1.0), b"c" * 30)          # 120 bytes: a goes
    assert hits.answer("a") is None and hits.answer("b") and hits.answer("c") and hits.size == 60
    hits.keep("d", ("ready", "w", 1.0), b"d" * 101)         # bigger than all: not kept
    assert hits.answer("d") is None and hits.size == 60
    hits.forget("b")
    assert hits.answer("b") is None and hits.size == 30


@pytest.mark.slow
def test_kept_answers_equal_the_full_path_and_follow_an_evict_elsewhere(tmp_path):
    a = Service(tmp_path / "cache", "--workers", "1")
    b = Service(tmp_path / "cache", "--api-only")        # SQLite state shared through the folder
    try:
        spec = {**TINY, "seed": 61}
        key = spec_key(spec)
        a.http.post("/masks", json=spec)
        a.wait(key)
        full = b.http.post("/masks", json=spec)            # the full path, kept
        kept = [b.http.post("/masks", json=spec) for _ in range(3)]
        assert {r.status_code for r in [full, *kept]} == {200}
        assert all(r.content == full.content and r.headers["content-type"] == full.headers["content-type"]
                   for r in kept)
        assert b.http.get(f"/masks/{key}").content == full.content
        time.sleep(CHECK_S + 0.1)
        assert b.http.post("/masks", json=spec).content == full.content   # checked again: same bytes

        assert a.http.delete(f"/masks/{key}").status_code == 204         # evicted on the other one
        assert b.http.get(f"/masks/{key}").status_code == 404
        again = b.http.post("/masks", json=spec)
        assert again.status_code == 202 and again.json()["files"] == []  # a new job, not the old record
        body = a.wait(key)
        assert body["created"] > full.json()["created"]
        check_files(b, b.http.post("/masks", json=spec).json())
    finally:
        a.stop()
        b.stop()


@pytest.mark.slow
def test_a_file_changed_behind_the_stores_back_is_noticed_on_the_next_check(tmp_path):
    s = Service(tmp_path / "cache", "--workers", "1")
    try:
        spec = {**TINY, "seed": 62}
        key = spec_key(spec)
        s.http.post("/masks", json=spec)
        s.wait(key)
        assert s.http.post("/masks", json=spec).status_code == 200      # kept
        path = s.cache / "entries" / key / "mask.npy"
        data = path.read_bytes()
        path.write_bytes(data[:-1] + bytes([data[-1] ^ 0xFF]))
        time.sleep(CHECK_S + 0.1)
        r = s.http.post("/masks", json=spec)
        assert r.status_code == 202 and "regenerating" in r.json()["error"]
        check_files(s, s.wait(key))
    finally:
        s.stop()


@pytest.mark.slow
def test_after_check_s_one_caller_takes_the_full_path_and_the_rest_keep_the_answer():
    hits = Hits()
    hits.keep("a", ("ready", "x", 1.0), b"answer")
    time.sleep(CHECK_S + 0.05)
    assert hits.answer("a") is None                          # this one checks the files again
    assert hits.answer("a") == (("ready", "x", 1.0), b"answer")   # the others meanwhile


def test_only_small_bodies_are_kept_parsed():
    hits = Hits()
    hits.keep_parsed(b"{}", ({}, "k"))
    hits.keep_parsed(b"{" + b" " * 2000 + b"}", ({}, "k"))     # padding: parsed each time
    assert hits.parsed(b"{}") == ({}, "k") and len(hits._bodies) == 1
