"""Cache entries: one folder per key under entries/, published whole, checked when read.

An entry folder appears by one rename of a finished staging folder (stbn.generate), so a
reader never sees part of one. Before any byte is served its file's sha256 is compared
with the record; a file that fails is never served and its entry is thrown away.
Throwing away is a rename into trash/ first, so the entry vanishes at once while open
downloads keep reading their (unlinked) files.

Scenes are small JSON records under scenes/KEY.json (KEY: the sha256 of the canonical
plan), beside the entries, so every replica that shares the cache folder sees them,
whichever job store (SQLite or Redis) it runs on. A scene's textures, once asked for,
are built from its members into builds/KEY (published whole, as entries are); they
count toward the scene's bytes and go with its record.
"""
import contextlib
import fcntl
import hashlib
import json
import logging
import os
import pathlib
import re
import shutil
import time
import uuid

KEY_RE = re.compile(r"[0-9a-f]{64}")
RECORD = "mask.json"
log = logging.getLogger("stbn.service.cache")


class Corrupt(Exception):
    """A file of an entry is missing or does not match its sha256."""


def _signature(st):
    # Any write to a file changes its ctime, so an unchanged signature means unchanged bytes.
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def sha256_of(f):
    h = hashlib.sha256()
    for block in iter(lambda: f.read(1 << 20), b""):
        h.update(block)
    f.seek(0)
    return h.hexdigest()


class Cache:
    def __init__(self, root):
        self.root = pathlib.Path(root)
        self.entries = self.root / "entries"
        self.trash = self.root / "trash"
        self.scenes = self.root / "scenes"
        self.builds = self.root / "builds"
        self.entries.mkdir(parents=True, exist_ok=True)
        for folder in (self.trash, self.scenes, self.builds):
            folder.mkdir(exist_ok=True)
        self._verified = {}   # path -> signature of the bytes whose sha256 matched
        self._records = {}    # key -> (signature, parsed mask.json)

    def entry(self, key):
        return self.entries / key

    def _check(self, path, f, expected):
        sig = _signature(os.fstat(f.fileno()))
        if self._verified.get(path) != sig:
            if sha256_of(f) != expected:
                raise Corrupt(f"{path.name} does not match its sha256")
            self._verified[path] = sig
        return sig

    def open_file(self, key, name, expected):
        """The file opened for reading after its sha256 check; raises Corrupt. Its
        attribute `checked` is the signature of the bytes that matched (unchanged())."""
        path = self.entry(key) / name
        try:
            f = open(path, "rb")
        except FileNotFoundError:
            raise Corrupt(f"{name} is missing") from None
        try:
            f.checked = self._check(path, f, expected)
        except BaseException:
            f.close()
            raise
        return f

    @staticmethod
    def unchanged(f):
        """Whether the file f (from open_file) still holds the bytes whose sha256 was
        checked. An entry evicted meanwhile is unlinked, which changes only the ctime:
        the same inode with no links left still holds them (nobody writes our files)."""
        st = os.fstat(f.fileno())
        sig = _signature(st)
        return sig == f.checked or (st.st_nlink == 0 and sig[:4] == f.checked[:4])

    def record(self, key, record_sha256, files=True):
        """The checked mask.json of a ready entry, its files checked too (files=False:
        not them, for a listing: each is checked when served); raises Corrupt."""
        with self.open_file(key, RECORD, record_sha256) as f:
            sig = _signature(os.fstat(f.fileno()))
            cached = self._records.get(key)
            record = cached[1] if cached and cached[0] == sig else json.loads(f.read())
            self._records[key] = (sig, record)
        for entry in record["files"] if files else ():
            path = self.entry(key) / entry["name"]
            try:
                known = self._verified.get(path) == _signature(os.stat(path))
            except FileNotFoundError:
                raise Corrupt(f"{entry['name']} is missing") from None
            if not known:         # one stat per file while its bytes are known good
                self.open_file(key, entry["name"], entry["sha256"]).close()
        return record

    def put_scene(self, plan, queue):
        """Record a scene plan once queue() (which queues its members) has returned;
        (its key, what queue() returned). The bytes are written to a temporary file
        first, so a scene that cannot be stored (full disk) queues nothing, and renamed
        into place only after queue(): a scene refused there (queue full) leaves no
        record. The same plan twice is one record (canonical bytes); the rename also
        dates it anew, its last use for eviction."""
        data = json.dumps(plan, sort_keys=True, separators=(",", ":")).encode()
        key = hashlib.sha256(data).hexdigest()
        tmp = self.scenes / f".{key}.{uuid.uuid4().hex}"
        try:
            tmp.write_bytes(data)
            queued = queue()
            os.replace(tmp, self.scenes / f"{key}.json")
        finally:
            tmp.unlink(missing_ok=True)
        return key, queued

    def delete_scene(self, key):
        """Remove a scene's record and its built textures (not its masks); False if
        there was no record."""
        self.discard_build(key)
        try:
            (self.scenes / f"{key}.json").unlink()
            return True
        except FileNotFoundError:
            return False

    def discard_build(self, key):
        """Remove a scene's built textures (built again when next asked for)."""
        self._remove(self.builds / key)

    def _build_bytes(self, key):
        try:
            return sum(p.stat().st_size for p in (self.builds / key).iterdir())
        except FileNotFoundError:
            return 0

    def _scene_files(self):
        """[(mtime, bytes, key)] of the recorded scenes."""
        found = []
        for path in self.scenes.glob("*.json"):
            try:
                st = path.stat()
            except FileNotFoundError:
                continue
            if KEY_RE.fullmatch(path.stem):
                found.append((st.st_mtime, st.st_size + self._build_bytes(path.stem), path.stem))
        return found

    def scene_bytes(self):
        """Bytes of the scene records and their built textures, which count toward the
        cache's size."""
        return sum(size for _, size, _ in self._scene_files())

    def scene(self, key):
        """The plan of a recorded scene, or None (also for a key that is not a sha256)."""
        if not KEY_RE.fullmatch(key):
            return None
        try:
            return json.loads((self.scenes / f"{key}.json").read_bytes())
        except (FileNotFoundError, ValueError):
            return None

    def scene_keys(self):
        """Keys of the recorded scenes, newest first."""
        return [key for _, _, key in sorted(self._scene_files(), reverse=True)]

    def sealed(self, key, spec):
        """(bytes, sha256 of mask.json) of a published entry of this key and spec, or
        None. Its mask.json has no known sha256 yet, so it must at least say whose it is."""
        folder = self.entry(key)
        try:
            with open(folder / RECORD, "rb") as f:
                record_sha256 = sha256_of(f)
                record = json.load(f)
            if record.get("key") != key or record.get("spec") != spec:
                return None
            self.record(key, record_sha256)
        except (OSError, ValueError, KeyError, TypeError, AttributeError, Corrupt):
            return None
        nbytes = sum((folder / e["name"]).stat().st_size for e in record["files"])
        return nbytes + (folder / RECORD).stat().st_size, record_sha256

    def discard(self, key, staging=False):
        """Remove the entry folder; with staging, also what a killed worker left (only
        the job's owner may do that: a live worker's staging looks the same)."""
        for path in [self.entry(key), *(self.entries.glob(f".{key}.*") if staging else ())]:
            self._remove(path)
        self._records.pop(key, None)

    def _remove(self, path):
        """Move a folder or file to the trash (one rename, so it vanishes whole), then delete it."""
        target = self.trash / f"{path.name.lstrip('.')}.{uuid.uuid4().hex}"
        try:
            os.rename(path, target)
        except FileNotFoundError:
            return
        remove_path(target)

    def empty_trash(self):
        """Delete what removals cut short by a crash left in the trash."""
        for leftover in self.trash.iterdir():
            remove_path(leftover)

    @contextlib.contextmanager
    def publishing(self):
        """Held while an upload is checked against its job and renamed into place, in
        every process that shares this folder: of two uploads of one job, the one
        answered 200 is the one whose files are published."""
        with open(self.root / "publish.lock", "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def sweep(self, store, idle_since):
        """Remove staging folders (and upload bodies) that no live job owns: a worker
        or service killed while writing leaves one. A key with no active job (it was
        cancelled, failed, evicted or made since) has no writer left: its leftovers go
        at once. A key whose job is active but has no live lease goes once its folder
        has not changed since idle_since (its worker may only be late to renew)."""
        from stbn.service.store import ACTIVE
        for path in self.scenes.glob(".*"):        # a scene record cut short by a crash
            try:
                if path.stat().st_mtime < idle_since:
                    path.unlink()
            except FileNotFoundError:
                pass
        for path in self.builds.glob(".*"):        # a scene build cut short (no lease: an hour)
            try:
                if path.stat().st_mtime < min(idle_since, time.time() - 3600):
                    self._remove(path)
            except FileNotFoundError:
                pass
        live = store.live_keys()
        for path in self.entries.glob(".*"):
            key = path.name[1:].partition(".")[0]
            if key in live:
                continue
            row = store.get(key) if KEY_RE.fullmatch(key) else None
            if row is not None and row["status"] in ACTIVE:
                try:
                    if path.stat().st_mtime >= idle_since:
                        continue
                except FileNotFoundError:
                    continue
            self._remove(path)

    def adopt_orphans(self, store):
        """Rows for published entries that have none (the queue file was lost), and
        away with entries that cannot be adopted, so that the rows count every byte
        on disk. An entry is adopted only if its mask.json's spec gives its key."""
        from stbn.spec import spec_key
        for folder in self.entries.iterdir():
            key = folder.name
            if not KEY_RE.fullmatch(key) or store.get(key) is not None:
                continue
            try:
                spec = json.loads((folder / RECORD).read_bytes())["spec"]
                sealed = self.sealed(key, spec) if spec_key(spec) == key else None
            except Exception:        # unreadable, or a spec that no longer checks out
                sealed = None
            if sealed is None or not store.adopt(key, spec, *sealed):
                self.discard(key)

    def trim(self, max_bytes, keep=(), stale_before=0.0):
        """Without a job store (`stbn scene build`'s member cache): drop the least
        recently used entries (a folder's mtime: its making or last use) until the
        entries fit max_bytes, never those in keep; and staging folders not written
        since stale_before (a build killed while writing leaves one)."""
        found = []
        for folder in self.entries.iterdir():
            try:
                mtime = folder.stat().st_mtime
                if not KEY_RE.fullmatch(folder.name):
                    if mtime < stale_before:
                        self._remove(folder)
                    continue
                found.append((mtime, sum(p.stat().st_size for p in folder.iterdir()), folder.name))
            except FileNotFoundError:      # removed meanwhile by another build
                continue
        total = sum(size for _, size, _ in found)
        for _, size, key in sorted(found):
            if total <= max_bytes:
                break
            if key not in keep:
                self.discard(key)
                total -= size

    def evict(self, store, max_bytes, idle_since):
        """Drop least recently used ready entries and scene records until the cache
        fits max_bytes (a scene's last use is its last POST).

        Entries being generated are not ready, and entries used since idle_since
        (being served) are skipped; both stay even if the cache stays too big.
        """
        scenes = self._scene_files()
        total = store.counts()[1] + sum(size for _, size, _ in scenes)
        if total <= max_bytes:
            return
        masks = [(c["last_used"], c["bytes"], c["key"], False) for c in store.eviction_candidates(idle_since)]
        for _, size, key, is_scene in sorted(masks + [(t, size, key, True) for t, size, key in scenes
                                                      if t < idle_since]):
            if total <= max_bytes:
                break
            if is_scene:
                if self.delete_scene(key):
                    total -= size
            elif store.drop_idle(key, idle_since):
                self.discard(key)
                total -= size


def remove_path(path):
    """Delete a file or a folder tree; what cannot be deleted is logged, not hidden."""
    def failed(function, name, exc_info):
        log.warning("could not remove %s: %s", name, exc_info[1])
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, onerror=failed)     # onexc from Python 3.12 only
        else:
            path.unlink(missing_ok=True)
    except OSError as e:
        failed(None, path, (None, e))
