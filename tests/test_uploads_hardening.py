"""Issue 23, uploads and cache clean-up under hostile and faulty use: what a job owner
(`stbn worker --server`, or anyone who holds a job) may upload, two uploads of one job,
a service or worker killed mid-upload or mid-job, a download of a file evicted or
changed meanwhile. Real `stbn serve` processes (and redis-server, `stbn worker`)."""
import concurrent.futures
import hashlib
import io
import json
import os
import pathlib
import signal
import subprocess
import tarfile
import threading
import time

import numpy as np
import pytest
from conftest import STBN, Service, run_cli
from test_celery import REDIS, Redis, Worker, _running, farm  # noqa: F401 (farm: the fixture)
from test_service import SLOW, TINY, check_files

TOKEN = "upload-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
needs_redis = pytest.mark.skipif(REDIS is None, reason="redis-server is not installed")


def _api(farm, *flags):
    """A replica of test_celery's farm that takes TOKEN."""
    return farm.api(*flags, env={"STBN_TOKENS": TOKEN})


def _made(tmp_path, raw):
    """(spec, key, {name: bytes}) of a mask generated here (the honest upload)."""
    from stbn.generate import generate
    from stbn.spec import request
    spec, key = request(raw)
    out = tmp_path / "made" / key
    generate(spec, key, out)
    return spec, key, {p.name: p.read_bytes() for p in out.iterdir()}


def _resealed(files, **record_changes):
    """files with a mask.json that lists them as they are: a self-consistent upload."""
    record = json.loads(files["mask.json"])
    record["files"] = [{"name": n, "bytes": len(d), "sha256": hashlib.sha256(d).hexdigest()}
                       for n, d in sorted(files.items()) if n != "mask.json"]
    record.update(record_changes)
    return {**files, "mask.json": json.dumps(record).encode()}


def _tar(files, extra=()):
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:", format=tarfile.GNU_FORMAT) as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
        for info in extra:
            tar.addfile(info)
    return buf.getvalue()


def _job(svc, farm, raw):
    """POST raw and claim its job as owner 'tester' (we play the worker, and say so as
    `stbn worker` does: the service queues no job that no worker would run)."""
    farm.redis.store.worker_seen("tester")
    key = svc.http.post("/masks", json=raw, headers=AUTH).json()["key"]
    outcome, _ = farm.redis.store.claim_key(key, "tester", 60)
    assert outcome == "claimed"
    return key


def _put(svc, key, body, record):
    return svc.http.put(f"/masks/{key}/upload", params={"owner": "tester"}, content=body,
                        headers={**AUTH, "X-Record-SHA256": hashlib.sha256(record).hexdigest()})


def _refused(r, status=422):
    assert r.status_code == status, r.text
    detail = r.json()["detail"]
    assert "\n" not in detail and len(detail) < 300, detail
    return detail


def _nothing_written(cache, key):
    entries = cache / "entries"
    assert not (entries / key).exists()
    assert not list(entries.glob(".*")), list(entries.glob(".*"))
    assert not any(p.is_file() for p in (cache / "trash").rglob("*"))


def _upload(svc, key, files):
    return _put(svc, key, _tar(files), files["mask.json"])


@pytest.mark.slow
@needs_redis
def test_special_and_sparse_members_are_refused_and_nothing_is_written(farm, tmp_path):
    svc = _api(farm, "--max-voxels", "1024")            # uploads up to 1024 * 64 B + 1 MiB
    raw = {**TINY, "seed": 81}
    _, key, files = _made(tmp_path, raw)
    _job(svc, farm, raw)
    # A GNU sparse mask.npy of 24 MiB in a tar of a few KB, listed with its real sha256
    # (old GNU and PAX sparse headers): its blocks would be written out in full.
    big = tmp_path / "sparse" / "mask.npy"
    big.parent.mkdir()
    with open(big, "wb") as f:
        f.write(files["mask.npy"][:128])
        f.truncate(24 << 20)
    (big.parent / "mask.json").write_bytes(_resealed({**files, "mask.npy": big.read_bytes()})["mask.json"])
    for flags in (["--format=gnu"], ["--format=pax", "--sparse-version=1.0"]):
        tar = tmp_path / "sparse.tar"
        subprocess.run(["tar", "-S", *flags, "-cf", tar, "-C", big.parent, "mask.json", "mask.npy"], check=True)
        assert tar.stat().st_size < 64 << 10
        assert "sparse" in _refused(_put(svc, key, tar.read_bytes(), (big.parent / "mask.json").read_bytes()))
    # Links, hard links, devices, fifos and folders, beside the honest files.
    specials = []
    for kind, extra in ((tarfile.SYMTYPE, {"linkname": "mask.npy"}), (tarfile.LNKTYPE, {"linkname": "mask.npy"}),
                        (tarfile.CHRTYPE, {"devmajor": 1, "devminor": 3}), (tarfile.FIFOTYPE, {}),
                        (tarfile.DIRTYPE, {})):
        info = tarfile.TarInfo("other")
        info.type = kind
        for k, v in extra.items():
            setattr(info, k, v)
        specials.append(info)
    for info in specials:
        assert "not a plain file" in _refused(_put(svc, key, _tar(files, [info]), files["mask.json"]))
    assert svc.http.get(f"/masks/{key}").json()["status"] == "running"
    _nothing_written(farm.cache, key)
    assert _upload(svc, key, files).status_code == 200


@pytest.mark.slow
@needs_redis
def test_uploaded_bytes_must_be_what_the_spec_gives_and_records_well_formed(farm, tmp_path):
    svc = _api(farm)
    raw = {**TINY, "seed": 82}
    _, key, files = _made(tmp_path, raw)
    _job(svc, farm, raw)
    values = np.load(io.BytesIO(files["mask.npy"]))

    def npy(array):
        buf = io.BytesIO()
        np.save(buf, array)
        return buf.getvalue()
    # Self-consistent, yet not this spec's mask (every sha256 matches its record).
    for content, line in (
            (npy(np.zeros_like(values)), "mask.npy: frame 0 does not hold each of the 256 ranks once"),
            (npy(values.astype(np.float64)), "mask.npy: must hold float32 of shape (4, 16, 16)"),
            (npy(values[:2]), "mask.npy: must hold float32 of shape (4, 16, 16)"),
            (npy(np.asfortranarray(values)), "in Fortran order"),
            (files["mask.npy"] + b"\0" * 64, "mask.npy: its size does not match its header"),
            (b"\x93NUMPY garbage", "mask.npy: not an npy file")):
        assert line in _refused(_upload(svc, key, _resealed({**files, "mask.npy": content})))
    other = {n: d for n, d in files.items() if n != "mask.npy"}
    assert "files must be those of the spec (mask.npy)" in _refused(
        _upload(svc, key, _resealed({**other, "mask_0000.png": b"\x89PNG"})))
    record = json.loads(files["mask.json"])
    for changes in ({"key": "0" * 64}, {"spec": {**record["spec"], "seed": 83}}, {"engine_version": "x"}):
        assert "is not the record of the job" in _refused(_upload(svc, key, _resealed(files, **changes)))
    # Badly shaped records whose sha256 matches the header: one line, never a 500.
    for text in ({**record, "files": "mask.npy"}, {k: v for k, v in record.items() if k != "files"},
                 [record], {**record, "files": [{"name": "mask.npy", "bytes": len(files["mask.npy"])}]},
                 {**record, "files": [{**record["files"][0], "bytes": "12"}]},
                 {**record, "files": [{**record["files"][0], "name": "x" * 300}]}):
        shaped = json.dumps(text).encode()
        assert _refused(_upload(svc, key, {**files, "mask.json": shaped})).startswith("mask.json: ")
    for text in (b"{not json", b"[" * 100_000 + b"]" * 100_000, b"\xff\xfe"):
        assert _refused(_upload(svc, key, {**files, "mask.json": text})).startswith("mask.json: ")
    long_name = {**files, "m" * 300: b"x"}
    assert "not a plain file" in _refused(_upload(svc, key, long_name))
    _nothing_written(farm.cache, key)
    assert _upload(svc, key, files).status_code == 200
    check_files(svc, svc.http.get(f"/masks/{key}").json())

    # Unit vectors of unit length; 8-bit frames of exact levels.
    raw = {"kind": "unitvec", "size": [8, 8, 4], "format": "npy", "iterations": 10, "seed": 84}
    _, key, files = _made(tmp_path, raw)
    _job(svc, farm, raw)
    vectors = np.load(io.BytesIO(files["mask.npy"]))
    assert "unit length" in _refused(_upload(svc, key, _resealed({**files, "mask.npy": npy(vectors * 0.5)})))
    assert _upload(svc, key, files).status_code == 200
    raw = {**TINY, "seed": 85, "format": "png8"}
    _, key, files = _made(tmp_path, raw)
    _job(svc, farm, raw)
    frames = dict(files, **{"mask_0001.png": files["mask_0000.png"][:-20]})     # cut short
    assert _refused(_upload(svc, key, _resealed(frames))).startswith("mask_0001.png: ")
    vector_frame = _made(tmp_path, {**raw, "kind": "unitvec", "iterations": 10})[2]["mask_0000.png"]
    assert "with 1 uint8 channel(s)" in _refused(_upload(svc, key, _resealed({**files, "mask_0002.png": vector_frame})))
    assert _upload(svc, key, files).status_code == 200


def _half_duplicated(data):
    """Each frame's texels with the larger half of component 1 replaced by those with
    the smaller half: every texel as the encoding writes one, the field biased."""
    flat = data.reshape(len(data), -1, data.shape[-1]).copy()
    for frame in flat:
        order = np.argsort(frame[:, 0], kind="stable")
        frame[order[len(order) // 2:]] = frame[order[:len(order) // 2]]
    return flat.reshape(data.shape)


@pytest.mark.slow
@needs_redis
def test_a_forged_vector_field_of_the_wrong_distribution_is_refused(farm, tmp_path):
    svc = _api(farm)
    raw = {"kind": "unitvec", "size": [16, 16, 2], "format": "npy", "iterations": 10, "seed": 87}
    _, key, files = _made(tmp_path, raw)
    _job(svc, farm, raw)
    vectors = np.load(io.BytesIO(files["mask.npy"]))
    buf = io.BytesIO()
    np.save(buf, np.broadcast_to(vectors[:, :1, :1], vectors.shape).copy())   # one direction everywhere
    constant = buf.getvalue()
    buf = io.BytesIO()
    np.save(buf, np.abs(vectors))           # unit vectors, all in one octant
    biased = buf.getvalue()
    for content in (constant, biased):
        line = _refused(_upload(svc, key, _resealed({**files, "mask.npy": content})))
        assert line.startswith("mask.npy: frame 0 is not distributed as kind unitvec draws it "
                               "(Kolmogorov-Smirnov distance "), line
    _nothing_written(farm.cache, key)
    assert _upload(svc, key, files).status_code == 200


@pytest.mark.slow
@needs_redis
def test_verify_uploads_makes_the_mask_again_and_refuses_other_bytes(farm, tmp_path):
    svc = _api(farm, "--verify-uploads", "1")
    raw = {**TINY, "seed": 86, "format": "png8"}
    _, key, files = _made(tmp_path, raw)
    _job(svc, farm, raw)
    # Each frame is an exact permutation, so no check without the engine can tell.
    swapped = _resealed({**files, "mask_0001.png": files["mask_0002.png"], "mask_0002.png": files["mask_0001.png"]})
    line = _refused(_upload(svc, key, swapped))
    assert line == "mask_0001.png: differs from this server's own generation of the spec (--verify-uploads)"
    assert f"upload of {key} by tester refused: {line}" in svc.output()
    assert svc.http.get(f"/masks/{key}").json()["status"] == "running"
    _nothing_written(farm.cache, key)
    assert _upload(svc, key, files).status_code == 200
    check_files(svc, svc.http.get(f"/masks/{key}").json())
    # A real remote worker's upload is made again too, and accepted: the same bytes.
    farm.worker("--server", svc.url, "--token", TOKEN)
    key = svc.http.post("/masks", json={**raw, "seed": 94}, headers=AUTH).json()["key"]
    check_files(svc, svc.wait(key, timeout=120))
    assert f"upload of {key}" not in svc.output()
    for bad in ("-1", "x", "2000000"):
        r = run_cli("serve", "--cache", tmp_path / "c", "--verify-uploads", bad, timeout=60)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--verify-uploads" in r.stderr, r.stderr


@pytest.mark.slow
@needs_redis
def test_of_two_overlapping_uploads_of_a_job_the_one_answered_200_is_published(farm, tmp_path):
    svc = _api(farm)
    jobs = []
    for seed in range(87, 93):
        raw = {**TINY, "size": [32, 32, 8], "seed": seed}
        _, key, files = _made(tmp_path, raw)
        _job(svc, farm, raw)
        values = np.load(io.BytesIO(files["mask.npy"]))
        values[0, 0, :2] = values[0, 0, 1::-1]        # still every rank once per frame
        buf = io.BytesIO()
        np.save(buf, values)
        jobs.append((key, [files, _resealed({**files, "mask.npy": buf.getvalue()})]))
    # Writes wait (as under a busy store) while both uploads of each job are checked.
    farm.redis.store.r.execute_command("CLIENT", "PAUSE", "2000", "WRITE")
    with concurrent.futures.ThreadPoolExecutor(12) as pool:
        answers = {(key, i): pool.submit(_upload, svc, key, variant)
                   for key, variants in jobs for i, variant in enumerate(variants)}
        answers = {k: f.result() for k, f in answers.items()}
    for key, variants in jobs:
        codes = [answers[key, i].status_code for i in (0, 1)]
        assert all(answers[key, i].status_code in (200, 409) for i in (0, 1)), answers[key, 0].text
        assert sorted(codes) == [200, 409], codes
        winner = variants[codes.index(200)]
        body = svc.http.get(f"/masks/{key}").json()
        assert body["status"] == "ready", body
        assert {f["name"]: f["sha256"] for f in body["files"]} == \
            {n: hashlib.sha256(d).hexdigest() for n, d in winner.items()}
        check_files(svc, body)


@pytest.mark.slow
@needs_redis
def test_an_upload_body_cut_off_by_a_kill_is_removed_at_restart(farm, tmp_path):
    svc = _api(farm)
    raw = {**TINY, "seed": 93}
    farm.redis.store.worker_seen("tester")            # we play the worker
    key = svc.http.post("/masks", json=raw, headers=AUTH).json()["key"]
    assert farm.redis.store.claim_key(key, "tester", 2)[0] == "claimed"

    def body():
        yield b"\0" * (1 << 20)
        time.sleep(30)                 # the service dies meanwhile
    sender = threading.Thread(target=lambda: _swallow(lambda: svc.http.put(
        f"/masks/{key}/upload", params={"owner": "tester"}, content=body(),
        headers={**AUTH, "X-Record-SHA256": "0" * 64})), daemon=True)
    sender.start()
    deadline = time.monotonic() + 30
    while not [p for p in (farm.cache / "entries").glob(f".{key}.upload-*") if p.stat().st_size]:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    svc.kill9()
    time.sleep(2.5)                    # the job's lease (2 s) runs out: nobody owns the body
    for _ in range(2):
        _api(farm).stop()
    assert not list((farm.cache / "entries").glob(".*"))
    assert not list((farm.cache / "trash").iterdir())


def _swallow(call):
    try:
        call()
    except Exception:
        pass


@pytest.mark.slow
@needs_redis
def test_a_server_worker_killed_mid_job_leaves_no_job_folder_after_the_next_start(farm, tmp_path):
    svc = _api(farm)
    tmp = tmp_path / "tmpdir"
    tmp.mkdir()
    env = {"TMPDIR": str(tmp)}
    worker = farm.worker("--server", svc.url, "--token", TOKEN, env=env)
    key = svc.http.post("/masks", json=SLOW, headers=AUTH).json()["key"]
    _running(svc, key)
    worker.kill9()
    left = list(tmp.glob("stbn-job-*"))
    assert left, list(tmp.iterdir())
    from stbn.service.worker import job_prefix
    alive = tmp / f"{job_prefix(os.getpid())}keep"     # a live process's (this one's)
    alive.mkdir()
    other = tmp / "stbn-job-unrelated"
    other.mkdir()
    farm.worker("--server", svc.url, "--token", TOKEN, env=env)
    assert not any(p.exists() for p in left)
    assert alive.is_dir() and other.is_dir()
    assert svc.wait(key, timeout=120)["status"] == "ready"      # the job went on elsewhere


def _worker_pid(svc):
    """The pid of the service's worker process (not multiprocessing's resource tracker)."""
    for pid in subprocess.run(["pgrep", "-P", str(svc.proc.pid)], capture_output=True,
                              text=True).stdout.split():
        if b"resource_tracker" not in pathlib.Path(f"/proc/{pid}/cmdline").read_bytes():
            return int(pid)
    raise AssertionError("no worker process")


@pytest.mark.slow
def test_a_killed_workers_staging_is_gone_once_its_job_is_cancelled_and_the_service_restarts(tmp_path):
    # The default lease (15 s): the phase reaches the store with a heartbeat, every 3 s,
    # so the files take longer than that to write (1024^2 16-bit noise frames).
    svc = Service(tmp_path / "cache", "--workers", "1", "--max-voxels", str(1 << 25))
    try:
        key = svc.http.post("/masks", json={"kind": "white", "size": [1024, 1024, 32], "format": "png16"}).json()["key"]
        deadline = time.monotonic() + 120
        while not (svc.http.get(f"/masks/{key}").json()["phase"] == "writing"
                   and list((svc.cache / "entries").glob(".*/*"))):
            assert time.monotonic() < deadline
            time.sleep(0.02)
        os.kill(_worker_pid(svc), signal.SIGKILL)           # mid-writing
        assert list((svc.cache / "entries").glob(".*"))
        assert svc.http.delete(f"/masks/{key}").json()["status"] == "cancelled"
    finally:
        svc.stop()
    svc = Service(tmp_path / "cache", "--workers", "1")
    try:
        assert not list((svc.cache / "entries").glob(".*"))
        assert svc.http.get("/healthz").json()["cache_bytes"] == 0
    finally:
        svc.stop()


def _fetch_paused(svc, key, out, meanwhile):
    """`stbn fetch` stopped as soon as it has the file's answer (it opens its output file
    then; the server is mid-file, held back by the socket buffers), meanwhile(), then resumed."""
    proc = subprocess.Popen(STBN + ["fetch", key, "--server", svc.url, "-o", str(out), "-q", "--timeout", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not list(out.parent.glob(f".{out.name}.*/*")):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.001)
    proc.send_signal(signal.SIGSTOP)
    try:
        meanwhile()
        time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGCONT)
    stdout, stderr = proc.communicate(timeout=120)
    return proc.returncode, stderr


@pytest.mark.slow
def test_a_download_of_an_evicted_file_ends_whole_and_a_cut_off_one_fails_clearly(tmp_path):
    svc = Service(tmp_path / "cache", "--workers", "1")
    try:
        spec = {"kind": "white", "size": [256, 256, 64], "format": "npy"}   # 16 MiB: outlasts the socket buffers
        key = svc.http.post("/masks", json=spec).json()["key"]
        body = svc.wait(key, timeout=120)
        (npy,) = [f for f in body["files"] if f["name"] == "mask.npy"]
        expected = (svc.cache / "entries" / key / "mask.npy").read_bytes()
        # Evicted meanwhile: the open file still holds the checked bytes, sent to the end.
        with svc.http.stream("GET", npy["url"]) as r:
            blocks = r.iter_raw(1 << 16)
            got = next(blocks)
            assert svc.http.delete(f"/masks/{key}").status_code == 204
            assert not (svc.cache / "entries" / key).exists()
            time.sleep(0.5)
            got += b"".join(blocks)
        assert got == expected and hashlib.sha256(got).hexdigest() == npy["sha256"]
        # Changed meanwhile: the server cuts the body off; the client says so, writes nothing.
        svc.http.post("/masks", json=spec)
        svc.wait(key, timeout=120)
        path = svc.cache / "entries" / key / "mask.npy"
        code, err = _fetch_paused(svc, key, tmp_path / "cut", lambda: os.utime(path, (1, 1)))
        assert code == 1, err
        assert err.count("\n") == 1 and "mask.npy: the download was cut off after" in err, err
        assert not (tmp_path / "cut").exists() and not list(tmp_path.glob(".cut.*"))
    finally:
        svc.stop()


HONEST = [
    {"kind": "scalar", "size": [8, 8, 4], "format": "png16"},
    {"kind": "scalar", "size": [8, 8, 4], "format": "exr-half", "layout": "stack"},
    {"kind": "scalar", "size": [8, 8, 2, 2], "format": "npy", "ranks": "volume"},
    {"kind": "scalar", "size": [8, 8, 4], "format": "tiff16", "time": "stratified"},
    {"kind": "bn2d", "size": [8, 8, 4], "format": "png8"},
    {"kind": "white", "size": [8, 8, 4], "format": "exr-float"},
    {"kind": "unitvec", "size": [8, 8, 4], "format": "png8", "iterations": 10},
    {"kind": "unitvec", "dim": 2, "size": [8, 8, 4], "format": "npy", "iterations": 10},
    {"kind": "hemisphere", "size": [8, 8, 4], "format": "exr-half", "iterations": 10},
    {"kind": "cosine", "size": [8, 8, 4], "format": "tiff16", "iterations": 10},
    {"kind": "cosine", "size": [8, 8, 4], "format": "exr-float", "iterations": 10},
    {"kind": "vector", "dim": 2, "range": "signed", "size": [8, 8, 4], "format": "png16", "iterations": 10},
    {"kind": "vector", "dim": 1, "size": [8, 8, 4], "format": "exr-half", "iterations": 10},
    {"kind": "vector", "dim": 4, "size": [8, 8, 4], "format": "npy", "iterations": 10},
]


@pytest.mark.parametrize("raw", HONEST, ids=lambda r: f"{r['kind']}-{r['format']}")
def test_honest_masks_pass_the_upload_checks_and_tampered_ones_do_not(raw, tmp_path):
    """The checks must never refuse what generate() writes; each kind's tampering is caught."""
    from stbn.kinds import KINDS
    from stbn.service import upload_check
    spec, key, files = _made(tmp_path, raw)
    folder = tmp_path / "made" / key
    assert sorted(files) == sorted(upload_check.file_names(spec) + ["mask.json"])
    upload_check.check_files(spec, folder)
    kind = KINDS[spec["kind"]]
    name = upload_check.file_names(spec)[0]
    if spec["format"] == "npy":
        shape = tuple(spec["size"][::-1]) + ((kind.components(spec),) if kind.vector else ())
        data = upload_check._npy(folder / name, shape).reshape(-1, 8, 8, shape[-1] if kind.vector else 1)
    else:
        data = upload_check._image(folder / name, 8, 8, 4 if kind.vector else 1, spec["format"],
                                   4 if spec["layout"] == "stack" else 1)
    tampered = data.copy()
    if not kind.vector:
        tampered[0, 0, 0] = tampered[0, 0, 1]        # one rank twice
    elif spec["kind"] == "vector" and spec["dim"] == 4:
        tampered[0, 0, 0] = 1.5                      # out of range
    elif spec["format"] == "npy" or spec["kind"] in upload_check.DIRECTIONS:
        tampered[0, 0, 0, 0] = tampered[0, 0, 0, 0] // 2 if tampered.dtype.kind == "u" else tampered[0, 0, 0, 0] / 2
        tampered[0, 0, 0, 1] = tampered[0, 0, 0, 0]  # no longer a unit vector
    else:
        tampered[0, 0, 0, 2] = tampered[0, 0, 0, 2] + 1   # an unused channel
    check = upload_check._vector if kind.vector else upload_check._ranks
    args = (spec, kind, tampered, name) if kind.vector else (spec, tampered, name)
    with pytest.raises(upload_check.Refused, match=name):
        check(*args)


SPREAD = [
    {"kind": "unitvec", "size": [16, 16, 2], "format": "npy", "iterations": 10},
    {"kind": "unitvec", "dim": 1, "size": [16, 16, 2], "format": "npy", "iterations": 10},
    {"kind": "unitvec", "dim": 2, "size": [16, 16, 2], "format": "exr-half", "iterations": 10},
    {"kind": "hemisphere", "size": [16, 16, 2], "format": "png16", "iterations": 10},
    {"kind": "cosine", "size": [16, 16, 2], "format": "tiff16", "layout": "stack", "iterations": 10},
    {"kind": "vector", "dim": 3, "range": "signed", "size": [16, 16, 2], "format": "tiff16", "iterations": 10},
    {"kind": "vector", "dim": 4, "size": [16, 16, 2], "format": "exr-float", "iterations": 10},
    {"kind": "cosine", "size": [128, 128, 2], "format": "png8", "iterations": 0},
]


@pytest.mark.parametrize("raw", SPREAD, ids=lambda r: f"{r['kind']}{r.get('dim', '')}-{r['format']}-{r['size'][0]}")
def test_vector_masks_must_hold_their_kinds_distribution(raw, tmp_path):
    """Honest masks pass; a constant field and one biased to half of each frame's
    values, every texel valid on its own, are refused."""
    from stbn.kinds import KINDS
    from stbn.service import upload_check
    spec, key, files = _made(tmp_path, raw)
    folder = tmp_path / "made" / key
    upload_check.check_files(spec, folder)
    kind, (w, h, frames), name = KINDS[spec["kind"]], spec["size"], upload_check.file_names(spec)[0]
    if spec["format"] == "npy":
        data = upload_check._npy(folder / name, (frames, h, w, kind.components(spec))).reshape(frames, h, w, -1)
    else:
        data = upload_check._image(folder / name, w, h, 4, spec["format"], frames if spec["layout"] == "stack" else 1)
    constant = np.broadcast_to(data[:, :1, :1], data.shape).copy()
    for forged in (constant, _half_duplicated(data)):
        with pytest.raises(upload_check.Refused, match=rf"^{name}: (the frame|frame 0) is not distributed as "
                                                       rf"kind {spec['kind']} draws it"):
            upload_check._vector(spec, kind, forged, name)
