"""Issue 26: hostile peers, round two. Nothing from the wire stops a worker, nothing leaks,
nothing forged lands. In-process where the wire is not the point (``Coordinator.serve`` is the
queryable's bytes-in, bytes-out); one zenoh test for the router's access control."""
from __future__ import annotations

import json
import struct

import pytest

from storage.store import Store
from workers import protocol as P
from workers.coordinator import Coordinator
from workers.scheduler import Scheduler


class _Payload:
    def __init__(self, data: bytes):
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Reply:
    def __init__(self, data: bytes):
        self.ok = type("Sample", (), {"payload": _Payload(data)})()


class FakeSession:
    """A zenoh session double: ``get`` hands the query to the coordinator (``Coordinator.serve``)
    and, first, to a rogue queryable on ``**`` that answers ``junk``."""

    def __init__(self, coord: Coordinator, junk: list[bytes]):
        self.coord, self.junk, self.handlers = coord, junk, coord.handlers()

    def get(self, key, payload, **_kw):
        name = key.rsplit("/", 1)[-1]
        return [_Reply(j) for j in self.junk] + [_Reply(self.coord.serve(name, self.handlers[name], payload))]


def _raw(header_bytes: bytes, body: bytes = b"") -> bytes:
    return struct.pack(">I", len(header_bytes)) + header_bytes + body


JUNK = [b"", b"\x00\x00", _raw(b"[1, 2, 3]"), _raw(b'"a string"'), _raw(b"null"), _raw(b"\xff\xfe not utf-8"),
        _raw(b"[" * 100_000 + b"]" * 100_000), _raw(b'{"a":' * 50_000 + b"1" + b"}" * 50_000),
        _raw(b'{"ok": true, "mac": 7}'), _raw(b'{"ok": true, "mac": ["x"]}'), struct.pack(">I", 2**32 - 1) + b"{}",
        _raw(json.dumps({"ok": True, "job": {"key": "0" * 64}, "mac": "0" * 64}).encode())]


@pytest.mark.timeout(60)
def test_replies_a_worker_cannot_decode_or_authenticate_are_no_reply(tmp_path):
    """Class 1: a rogue queryable's reply whose header is not an object, is deeply nested, huge,
    not UTF-8 or truncated is dropped: the worker takes the coordinator's reply, or NoReply."""
    coord = Coordinator(Store(tmp_path / "s"), Scheduler(tmp_path / "db.sqlite"), code_digest="same")
    t = P.ZenohTransport(FakeSession(coord, JUNK), token=coord.token)
    h, _ = t.request("status", {})
    assert h["ok"] and "status" in h
    for junk in JUNK:  # alone, each is no reply at all (retry later), never an exception of another kind
        alone = P.ZenohTransport(type("S", (), {"get": lambda self, *a, **k: [_Reply(junk)]})(), token=coord.token)
        with pytest.raises(P.NoReply):
            alone.request("status", {})


def _coord(tmp_path, **kw) -> Coordinator:
    return Coordinator(Store(tmp_path / "s"), Scheduler(tmp_path / "db.sqlite"), code_digest="same", **kw)


@pytest.mark.timeout(60)
def test_nothing_is_parsed_before_the_envelope_is_authenticated(tmp_path, monkeypatch):
    """Class 6: a 50 MB header, a forged envelope, garbage: refused by a length or tag check over
    the raw bytes, without one JSON parse; an honest call still answers."""
    coord = _coord(tmp_path)
    fn = coord.handlers()["status"]
    parsed = []
    real_loads = json.loads
    monkeypatch.setattr(json, "loads", lambda s, *a, **k: (parsed.append(len(s)), real_loads(s, *a, **k))[1])
    big = b"{" + b'"a":1,' * ((50 << 20) // 6) + b'"v":2}'
    forged = P.A.MAGIC + b"\0" * 12 + b"x" * (1 << 20)
    for payload in (_raw(big), forged, _raw(b"[" * 10_000), b"", P.pack(P.seal_request(coord.token, "status", {"v": 2}))):
        out = coord.serve("status", fn, payload)
        assert len(out) <= P.MAX_PLAIN_REPLY and not out.startswith(P.A.MAGIC)  # a plain refusal
        h = real_loads(out[4:])
        assert not h["ok"] and ("limit" in h["error"] or h["error"] == P.UNAUTHENTICATED)
    assert parsed == []  # not one header was parsed
    h, _ = P.ZenohTransport(FakeSession(coord, []), token=coord.token).request("status", {})
    assert h["ok"] and parsed  # the honest one is


def _recording(handlers: dict) -> tuple[dict, dict]:
    """Handlers that keep every request they answer (what a peer on the wire would capture)."""
    seen: dict[str, list] = {}

    def rec(name):
        def handle(h, b):
            seen.setdefault(name, []).append((h, b))
            return handlers[name](h, b)
        return handle
    return {n: rec(n) for n in handlers}, seen


@pytest.mark.timeout(60)
def test_a_request_captured_before_a_coordinator_restart_is_void_after_it(tmp_path):
    """Class 3: a signed register + fail captured from coordinator A, replayed (within the
    timestamp window) to coordinator B restarted on the same store, changes nothing."""
    from tests.test_workers import make_job

    store, job = Store(tmp_path / "s"), make_job("j", {"x": 1})
    sched = Scheduler.for_store(store)
    sched.add_jobs([job])
    a = Coordinator(store, sched, code_digest="same")
    handlers, seen = _recording(a.handlers())
    t = P.LocalTransport(handlers, a.token)
    assert t.request("register", {"worker": "w1", "code_digest": "same", "slots": 1})[0]["ok"]
    assert t.request("claim", {"worker": "w1", "resources": {"cpu": 1, "gpu": 0}})[0]["job"]["key"] == job["key"]
    h, _ = t.request("heartbeat", {"worker": "w1", "key": job["key"], "attempt": 1, "progress": 0.5})
    assert h["ok"] and h["current"]
    a.close()
    sched.close()
    sched = Scheduler.for_store(store)  # the restart: same store, same database, same token
    b = Coordinator(store, sched, code_digest="same")
    assert b.token == a.token and b.instance != a.instance
    hb = b.handlers()
    assert hb["register"](*seen["register"][0])[0]["ok"]  # a replayed register only re-registers w1
    h, _ = hb["heartbeat"](*seen["heartbeat"][0])
    assert not h["ok"] and h["register"] and "another coordinator instance" in h["error"]
    forged_fail = P.seal_request(a.token, "fail", {"v": P.PROTOCOL_VERSION, "worker": "w1", "key": job["key"],
                                                    "attempt": 1, "error": "x", "instance": a.instance})
    assert not hb["fail"](forged_fail, b"")[0]["ok"]  # a request bound to A's instance, even a fresh one
    assert [x["outcome"] for x in sched.attempts(job["key"])] == [None]  # nothing recorded
    # the honest worker re-registers (learns B's instance) and carries on
    t2 = P.LocalTransport(hb, b.token)
    assert t2.request("register", {"worker": "w1", "code_digest": "same", "slots": 1})[0]["ok"]
    assert t2.request("heartbeat", {"worker": "w1", "key": job["key"], "attempt": 1})[0]["current"]
    sched.close()


@pytest.mark.timeout(60)
def test_uploads_are_bounded_by_their_manifest_reaped_and_need_the_lease_at_commit(tmp_path):
    """Class 5: a chunk past its file's declared size is refused (no sparse 4 GiB file); an idle
    upload is reaped; an upload whose lease moved on before the commit never lands."""
    from tests.test_workers import _leased, _one_artifact, make_job

    coord = _coord(tmp_path)
    up = Store(tmp_path / "up")
    job = make_job("j", {"x": 1, "payload_kb": 1})
    key = _one_artifact(up, job)
    man = up.manifest(key)
    t = _leased(coord, job)

    def begin():
        h, _ = t.request("blob_put_begin", {"key": key, "manifest": man, "worker": "w1", "attempt": 1})
        return h["upload"]

    upload = begin()
    for offset in (4 << 30, -1, man["files"]["out.json"]["size"]):
        h, _ = t.request("blob_put_chunk", {"upload": upload, "file": "out.json", "offset": offset,
                                            "sha256": P.sha256_bytes(b"x")}, b"x")
        assert not h["ok"] and "outside its declared" in h["error"], offset
    tmp = coord.blobs._uploads[upload]["tmp"]
    assert sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file()) == 0
    h, _ = t.request("blob_put_begin", {"key": key, "worker": "w1", "manifest": {
        **man, "files": {"out.json": {"sha256": "0" * 64, "size": -5}}}})
    assert not h["ok"] and "size" in h["error"]
    # abandoned: reaped after the idle timeout, its temporary directory removed
    assert coord.blobs.reap() == []
    assert coord.blobs.reap(now=coord.blobs.clock() + 2 * coord.blobs.idle_s) == [key] and not tmp.exists()
    h, _ = t.request("blob_put_chunk", {"upload": upload, "file": "out.json", "offset": 0, "sha256": "0" * 64}, b"")
    assert not h["ok"] and "unknown upload" in h["error"]
    # every chunk sent under the lease, then the lease is lost: the commit is refused
    upload = begin()
    data = (up.artifact_dir(key) / "out.json").read_bytes()
    for name in man["files"]:
        data = (up.artifact_dir(key) / name).read_bytes()
        assert t.request("blob_put_chunk", {"upload": upload, "file": name, "offset": 0,
                                            "sha256": P.sha256_bytes(data)}, data)[0]["ok"]
    coord.scheduler.worker_lost("w1")
    h, _ = t.request("blob_put_end", {"upload": upload})
    assert not h["ok"] and "no longer holds the lease" in h["error"]
    assert not coord.store.has(key)


@pytest.mark.timeout(60)
def test_a_worker_whose_clock_is_off_is_told_so_and_the_coordinator_logs_it(tmp_path):
    """Class 10: a request outside the timestamp window gets a signed answer naming the clocks
    (the worker logs it, not "coordinator not answering"), and the coordinator logs it too."""
    import threading
    import time

    from workers.worker import Worker

    coord_log, worker_log = [], []
    coord = _coord(tmp_path, log=coord_log.append)
    coord._guard.clock = lambda: time.time() + 600  # the coordinator's clock is 10 minutes ahead
    w = Worker("inprocess", store=Store(tmp_path / "w"), isolation="inprocess", code_digest="same",
               log=worker_log.append, transport=P.LocalTransport(coord.handlers(), coord.token))
    t = threading.Thread(target=w.run, daemon=True)
    t.start()
    try:
        from tests.test_workers import wait_for
        wait_for(lambda: any(P.SKEWED in m for m in worker_log), 20, "the worker's log line")
    finally:
        w.shutdown()
        t.join(timeout=10)
    assert P.SKEWED == "request timestamp outside the 120 s window: check the clocks"
    assert any(P.SKEWED in m for m in coord_log)
    assert not any("not answering" in m for m in worker_log)


def test_is_loopback_parses_addresses():
    """Class 10: a host name that starts with 127. is a host name, not loopback."""
    from workers.coordinator import CoordinatorError, check_listen

    assert [P.is_loopback(h) for h in ("127.0.0.1", "127.1.2.3", "::1", "localhost")] == [True] * 4
    assert not any(P.is_loopback(h) for h in ("127.evil.com", "127.0.0.1.nip.io", "10.0.0.1", "0.0.0.0", "", "::"))
    with pytest.raises(CoordinatorError, match="--allow-remote"):
        check_listen("tcp/127.evil.com:7447", allow_remote=False, auth=None, auth_dictionary=None, tls=None)


def _sealed(token: bytes, n: int, ts: float) -> list[dict]:
    out = []
    for _ in range(n):
        h = {**P.seal_request(token, "status", {"v": P.PROTOCOL_VERSION}), "ts": ts}
        out.append({**h, "mac": P._mac(token, "request:status", h, b"")})
    return out


@pytest.mark.timeout(120)
def test_the_replay_guard_costs_the_same_per_request_whatever_it_remembers(tmp_path):
    """Class 7: checking a request with 20,000 nonces in the window costs about what it costs
    with none (a ratio of two timings on this machine, not a wall-clock bound); replays are still
    refused across buckets, and buckets past the window are dropped."""
    import time

    token, now = b"k" * 32, [1_000_000.0]
    clock = lambda: now[0]  # noqa: E731

    def cost(guard, batch) -> float:
        t = time.perf_counter()
        assert all(guard.problem("status", h, b"") is None for h in batch)
        return time.perf_counter() - t

    busy = P.RequestGuard(token, clock)
    for i in range(20):  # 20,000 nonces spread over the last 100 s
        for h in _sealed(token, 1000, now[0] - 100 + 5 * i):
            assert busy.problem("status", h, b"") is None
    ratios = []
    for _ in range(3):
        batch_busy, batch_idle = _sealed(token, 1000, now[0]), _sealed(token, 1000, now[0])
        ratios.append(cost(busy, batch_busy) / cost(P.RequestGuard(token, clock), batch_idle))
    assert min(ratios) < 3, ratios  # the old guard rebuilt its 20,000-entry dict per request: ~100x

    guard = P.RequestGuard(token, clock)
    (h,) = _sealed(token, 1, now[0])
    assert guard.problem("status", h, b"") is None
    now[0] += 60  # other buckets fill meanwhile
    for x in _sealed(token, 10, now[0]):
        guard.problem("status", x, b"")
    assert guard.problem("status", h, b"") == "replayed request: refused"
    now[0] += 200
    assert guard.problem("status", h, b"") == P.SKEWED  # outside the window: refused by its timestamp
    guard.problem("status", _sealed(token, 1, now[0])[0], b"")
    assert guard.remembered() == 1  # the old buckets went, whole


from tests.test_workers import cluster  # noqa: E402,F401 - the fixture: a coordinator and worker processes


@pytest.mark.timeout(120)
@pytest.mark.parametrize("acl", [True, False], ids=["router-acl", "envelope-only"])
def test_wildcard_queryables_hear_nothing_and_read_nothing(cluster, tmp_path, monkeypatch, acl):  # noqa: F811
    """Class 2: a peer without the token declares queryables on ``**`` and friends (and a
    liveliness subscriber) and answers junk. With the router's deny-by-default access control it
    hears nothing; without it (envelope-only) it hears only ciphertext: no params, no names,
    no RPC. Either way the worker runs its job once and carries on."""
    import time

    import zenoh

    from tests.test_workers import done_once, make_job, wait_for

    if not acl:
        config = P.zenoh_config
        monkeypatch.setattr(P, "zenoh_config", lambda *a, **k: config(*a, **{**k, "private_rpc_ns": None}))
    secret = "s3cret-param-value"
    job = make_job("j", {"x": 3, "log": str(tmp_path / f"{secret}.log")})
    start, worker = cluster
    store, sched, coord, port = start([])
    rogue = zenoh.open(P.zenoh_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
    heard, seen = [], []

    def answer(q):
        heard.append(q.payload.to_bytes() if q.payload is not None else b"")
        q.reply(q.key_expr, b"\x00\x00\x00\x02[]")  # a header that is not an object

    decls = [rogue.declare_queryable(k, answer) for k in ("**", "hwm/**", "hwm/rpc/*", "hwm/*/claim")]
    decls.append(rogue.liveliness().declare_subscriber("**", lambda s: seen.append(str(s.key_expr)), history=True))
    try:
        time.sleep(0.5)
        worker(port)
        sched.add_jobs([job])
        wait_for(sched.finished, 60, "the job")
        done_once(sched, [job["key"]])
        time.sleep(0.3)
        if acl:
            assert heard == [] and seen == []
        else:
            assert len(heard) > 3 and all(h.startswith(P.A.MAGIC) for h in heard)
            for plain in (secret.encode(), b"worker", b"claim", b"code_digest", job["key"].encode()):
                assert not any(plain in h for h in heard), plain
    finally:
        for d in decls:
            d.undeclare()
        rogue.close()
