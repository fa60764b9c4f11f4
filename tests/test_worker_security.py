"""Workers under attack: corrupted and forged transfers, results for other params, jobs whose key does not follow, requests without the run token, rogue queryables, TLS (the coordinator and real worker processes)."""
from __future__ import annotations

import socket
import subprocess
import time
from pathlib import Path

import pytest

from storage.store import Store
from workers import protocol as P
from workers.coordinator import Coordinator, CoordinatorError, check_listen
from workers.execute import execute
from workers.scheduler import Scheduler

from tests.test_workers import (FlippingTransport, _leased, _one_artifact, _try_status, cluster, done_once,  # noqa: F401 - cluster: the fixture
                                free_port, make_job, matrix, wait_for)


@pytest.mark.timeout(60)
def test_corrupt_blob_in_transit_is_rejected_and_refetched(tmp_path):
    src = Store(tmp_path / "src")
    key = _one_artifact(src, make_job("blob", {"x": 1}))
    coord = Coordinator(src, Scheduler(tmp_path / "db.sqlite"), code_digest="same")
    wire = FlippingTransport(P.LocalTransport(coord.handlers(), coord.token), n=2)
    dst = Store(tmp_path / "dst")
    stats = {}
    man = P.fetch_artifact(wire, dst, key, chunk_size=64 * 1024, stats=stats)
    assert wire.flipped == 2 and stats["rejected_chunks"] == 2
    assert stats["bytes"] == sum(f["size"] for f in man["files"].values())
    dst.verify(key)  # full sha256 check of what was committed
    assert man["files"] == src.manifest(key)["files"]

    # a byte flipped in the source store itself: every re-fetch is rejected, nothing is committed
    blob = src.artifact_dir(key) / "blob.bin"
    data = bytearray(blob.read_bytes())
    data[1000] ^= 1
    blob.write_bytes(bytes(data))
    dst2 = Store(tmp_path / "dst2")
    with pytest.raises(P.ProtocolError, match="does not match its sha256"):
        P.fetch_artifact(P.LocalTransport(coord.handlers(), coord.token), dst2, key, chunk_size=64 * 1024, retries=1)
    assert not dst2.has(key)

    # upload path: a chunk whose bytes do not match its hash is refused by the coordinator
    up = Store(tmp_path / "up")
    job2 = make_job("blob2", {"x": 2, "payload_kb": 10})
    key2 = _one_artifact(up, job2)
    t = _leased(coord, job2)
    h, _ = t.request("blob_put_begin", {"key": key2, "manifest": up.manifest(key2), "worker": "w1"})
    h, _ = t.request("blob_put_chunk", {"upload": h["upload"], "file": "out.json", "offset": 0,
                                        "sha256": "0" * 64}, b"{}")
    assert not h["ok"] and "sha256" in h["error"]
    assert P.upload_artifact(t, up, key2, worker="w1") is True and src.has(key2)
    src.verify(key2)


@pytest.mark.timeout(60)
def test_forged_blob_requests_are_refused(tmp_path):
    """Issue 14, cases 1 and 3, as an unauthenticated loopback client would try them."""
    store = Store(tmp_path / "store")
    key = _one_artifact(store, make_job("blob", {"x": 1}), payload_kb=1)
    coord = Coordinator(store, Scheduler(tmp_path / "db.sqlite"), code_digest="same")
    t = P.LocalTransport(coord.handlers(), coord.token)
    outside = tmp_path / "secret.txt"
    outside.write_text("not yours")
    # 1. keys and file names that walk out of the store
    for bad in ("../../" + "a" * 58, "A" * 64, "a" * 63, str(tmp_path)):
        h, _ = t.request("blob_get", {"key": bad, "file": "out.json", "offset": 0, "size": 10})
        assert not h["ok"] and "invalid artifact key" in h["error"]
    h, _ = t.request("blob_get", {"key": key, "file": "../../../secret.txt", "offset": 0, "size": 10})
    assert not h["ok"] and "invalid artifact file name" in h["error"]
    # a symlink planted inside an artifact is not followed
    link = store.artifact_dir(key) / "out.json"
    link.unlink()
    link.symlink_to(outside)
    h, b = t.request("blob_get", {"key": key, "file": "out.json", "offset": 0, "size": 10})
    assert not h["ok"] and b"not yours" not in b
    # 3. an upload for a pending job from a client that is not its lease holder
    victim = make_job("victim", {"x": 7})
    coord.scheduler.add_jobs([victim])
    forged = {"key": victim["key"], "manifest": {"files": {"out.json": {"sha256": "0" * 64, "size": 2}}}}
    h, _ = t.request("blob_put_begin", forged)
    assert not h["ok"] and "register" in h["error"]
    assert t.request("register", {"worker": "rogue", "code_digest": "same", "slots": 1})[0]["ok"]
    h, _ = t.request("blob_put_begin", {**forged, "worker": "rogue"})
    assert not h["ok"] and "holds no lease" in h["error"]
    h, _ = t.request("blob_put_begin", {**forged, "key": "../../x", "worker": "rogue"})
    assert not h["ok"] and "invalid artifact key" in h["error"]
    assert not store.has(victim["key"]) and not (tmp_path / "x").exists()


@pytest.mark.timeout(60)
def test_a_lease_holder_cannot_upload_a_result_computed_for_other_params(tmp_path):
    """Issue 14: the coordinator accepts a result only as what was planned under its key."""
    store = Store(tmp_path / "s")
    coord = Coordinator(store, Scheduler(tmp_path / "db.sqlite"), code_digest="same")
    job, other = make_job("j", {"x": 1, "payload_kb": 1}), make_job("o", {"x": 2, "payload_kb": 1})
    up = Store(tmp_path / "up")
    _one_artifact(up, job)
    _one_artifact(up, other)
    t = _leased(coord, job)
    h, _ = t.request("blob_put_begin", {"key": job["key"], "manifest": up.manifest(other["key"]), "worker": "w1"})
    assert not h["ok"] and "does not match its job" in h["error"] and "params" in h["error"]
    assert P.upload_artifact(t, up, job["key"], worker="w1") is True and store.has(job["key"])


@pytest.mark.timeout(60)
def test_refusals_one_line(tmp_path):
    coord = Coordinator(Store(tmp_path / "s"), Scheduler(tmp_path / "db.sqlite"), code_digest="a" * 64)
    h, _ = P.LocalTransport(coord.handlers(), coord.token).request("register", {"worker": "w", "code_digest": "b" * 64})
    assert not h["ok"] and "bbbbbbbbbbbb" in h["error"] and "aaaaaaaaaaaa" in h["error"]
    assert "\n" not in h["error"]
    with pytest.raises(CoordinatorError, match="--allow-remote"):
        check_listen("tcp/0.0.0.0:7447", allow_remote=False, auth=None, auth_dictionary=None, tls=None)
    with pytest.raises(CoordinatorError, match="authentication"):
        check_listen("tcp/10.1.2.3:7447", allow_remote=True, auth=None, auth_dictionary=None, tls=None)
    # a port in use: one line naming the port and --port
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        c = Coordinator(Store(tmp_path / "s"), Scheduler(tmp_path / "db2.sqlite"), f"tcp/127.0.0.1:{port}")
        with pytest.raises(CoordinatorError, match=rf"port {port} is already in use.*--port"):
            c.start()


@pytest.mark.timeout(90)
def test_a_job_whose_key_does_not_follow_from_its_spec_or_code_is_refused(tmp_path):
    """Issue 14, case 5: a spec edited after planning (here its params) or planned with other code
    must not run under its key; the worker recomputes both before running."""
    from workers.runner import StaleJobError, execute_job
    store = Store(tmp_path / "s")
    job = make_job("ok", {"x": 1})
    assert execute_job(job, store)["summary"]
    for bad in ({**make_job("p", {"x": 1}), "params": {"x": 666}},  # forged / edited params
                {**make_job("c", {"x": 2}), "code_digest": "0" * 64},  # planned with other code
                {**make_job("s", {"x": 3}), "seed": 12345}):  # a seed not derived from the key
        with pytest.raises(StaleJobError):
            execute_job(bad, store)
        assert not store.has(bad["key"])


def test_requests_without_the_run_token_are_refused(tmp_path):
    """Issue 14, cases 2-3: a client without the store's run token can call nothing (not even
    register or status); a captured request cannot be replayed or altered."""
    store = Store(tmp_path / "store")
    coord = Coordinator(store, Scheduler(tmp_path / "db.sqlite"), code_digest="same")
    assert (store.state_dir() / P.TOKEN_FILE).stat().st_mode & 0o077 == 0  # owner-only
    anonymous, wrong = P.LocalTransport(coord.handlers()), P.LocalTransport(coord.handlers(), b"\0" * 32)
    for name in P.RPCS:
        h, _ = anonymous.request(name, {"worker": "rogue", "code_digest": "same"})
        assert not h["ok"] and h["error"] == P.UNAUTHENTICATED and h["fatal"], name
    with pytest.raises(P.AuthenticationError, match="run token"):
        wrong.request("register", {"worker": "rogue", "code_digest": "same"})
    assert coord.scheduler.status()["workers"] == []
    handlers = coord.handlers()
    sealed = P.seal_request(coord.token, "register", {"v": P.PROTOCOL_VERSION, "worker": "w", "code_digest": "same"})
    assert handlers["register"](sealed, b"")[0]["ok"]
    assert handlers["register"](sealed, b"")[0]["error"] == "replayed request: refused"
    again = P.seal_request(coord.token, "register", {"v": P.PROTOCOL_VERSION, "worker": "w", "code_digest": "same"})
    assert handlers["register"]({**again, "worker": "evil"}, b"")[0]["error"] == P.UNAUTHENTICATED  # altered
    old = P.seal_request(coord.token, "status", {"v": P.PROTOCOL_VERSION})
    old = {**old, "ts": old["ts"] - 2 * P.MAX_SKEW_S}
    old["mac"] = P._mac(coord.token, "request:status", old, b"")
    assert "outside the 120 s window: check the clocks" in handlers["status"](old, b"")[0]["error"]  # issue 26


ROGUE_STAGE = '''
from pathlib import Path
Path({marker!r}).write_text("rogue code ran")  # on import: before any heartbeat could stop it
def run(p, ctx):
    pass
'''


@pytest.mark.timeout(90)
def test_a_rogue_queryable_cannot_hand_a_worker_a_job(cluster, tmp_path, monkeypatch):
    """Issue 14, case 2: a peer on the port answers `claim` with a job whose code is its own;
    the worker ignores the unsigned reply, runs the coordinator's job, and never the rogue's.
    The router's access control (which keeps the rogue's queryable off the rpc keys, tested
    below) is off here: the signed replies must hold on their own."""
    import zenoh

    config = P.zenoh_config
    monkeypatch.setattr(P, "zenoh_config", lambda *a, **k: config(*a, **{**k, "private_rpc_ns": None}))

    marker = tmp_path / "pwned"
    (tmp_path / "evil").mkdir()
    (tmp_path / "evil" / "__init__.py").write_text("")
    (tmp_path / "evil" / "stage.py").write_text(ROGUE_STAGE.format(marker=str(marker)))
    real = make_job("real", {"x": 5})
    start, worker = cluster
    store, sched, coord, port = start([])  # nothing to do yet: the worker keeps asking, the rogue answers
    forged = {**make_job("forged", {"x": 1}), "entry": "evil.stage:run", "code_roots": [str(tmp_path)], "attempt": 1}
    rogue = zenoh.open(P.zenoh_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
    answered = []

    def answer(query):  # every RPC: a job for claim, "carry on" for heartbeats, yes to the rest
        name = str(query.key_expr).rsplit("/", 1)[-1]
        answered.append(name)
        query.reply(query.key_expr, P.pack({"ok": True, "job": forged, "current": True, "recorded": True}))

    decl = rogue.declare_queryable(P.rpc_key("hwm", "*"), answer)
    try:
        time.sleep(0.5)  # the rogue's queryable is known to the router before the worker asks
        worker(port)
        wait_for(lambda: answered.count("claim") > 20, 30, "claims reaching the rogue")
        time.sleep(1.0)
        assert not marker.exists()
        sched.add_jobs([real])
        wait_for(sched.finished, 60, "the real job")
        done_once(sched, [real["key"]])
        assert not marker.exists()
    finally:
        decl.undeclare()
        rogue.close()


def test_the_router_drops_queryables_other_sessions_declare_on_the_rpc_keys(tmp_path):
    """Issue 14: zenoh 1.x access control on the coordinator's router denies remote
    declare_queryable under hwm/rpc/**: a rogue's queryable never answers (its signed-reply check
    is the second line, tested above)."""
    import zenoh

    port = free_port()
    coord = Coordinator(Store(tmp_path / "s"), Scheduler(tmp_path / "db.sqlite"), f"tcp/127.0.0.1:{port}",
                        log=lambda m: None).start()
    rogue = zenoh.open(P.zenoh_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
    client = zenoh.open(P.zenoh_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        decls = [rogue.declare_queryable(k, lambda q: q.reply(q.key_expr, P.pack({"ok": True, "rogue": True})))
                 for k in (P.rpc_key("hwm", "status"), "hwm/elsewhere")]
        time.sleep(0.5)

        def replies(key):
            got = client.get(key, payload=P.pack(P.seal_request(coord.token, "status", {})), timeout=2.0,
                             target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE)
            return [P.unpack(r.ok.payload.to_bytes())[0] for r in got if r.ok]

        rpc = replies(P.rpc_key("hwm", "status"))
        assert rpc and not any(h.get("rogue") for h in rpc)  # only the coordinator answered
        assert not any(h.get("rogue") for h in replies("hwm/elsewhere"))  # denied by default (issue 26)
        for d in decls:
            d.undeclare()
    finally:
        rogue.close()
        client.close()
        coord.close()


def _make_tls_certs(d: Path) -> tuple[Path, Path, Path]:
    """A throwaway CA and a localhost / 127.0.0.1 server certificate it signed (openssl CLI)."""
    import shutil as sh

    if sh.which("openssl") is None:
        pytest.skip("openssl not installed")
    run = lambda *a: subprocess.run(["openssl", *a], cwd=d, check=True, capture_output=True)  # noqa: E731
    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=hwm test CA")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "key.pem", "-out", "leaf.csr", "-subj", "/CN=localhost")
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n")
    run("x509", "-req", "-in", "leaf.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out", "cert.pem",
        "-days", "2", "-extfile", "ext.cnf")
    return d / "ca.pem", d / "cert.pem", d / "key.pem"


@pytest.mark.timeout(90)
def test_tls_run_uses_tls_for_its_own_workers_and_still_needs_the_token(tmp_path):
    """Issue 14, case 4: a TLS run's local workers connect over TLS (they used tcp/ and the run
    gave up); a client that holds only the CA certificate gets nothing without the run token."""
    import zenoh

    ca, cert, key = _make_tls_certs(tmp_path)
    store = Store(tmp_path / "store")
    jobs = matrix(2, "tls")
    port = free_port()
    tls = {"listen_certificate": str(cert), "listen_private_key": str(key)}
    outcomes = execute(jobs, store, workers=1, port=port, lease_s=5.0, tls=tls, tls_ca=str(ca),
                               log=lambda m: None)
    assert [o.status for o in outcomes] == ["done", "done"]
    with pytest.raises(CoordinatorError, match="--tls-ca"):
        execute(matrix(1, "again"), store, workers=1, port=free_port(), tls=tls, log=lambda m: None)
    coord = Coordinator(store, Scheduler(tmp_path / "db.sqlite"), f"tls/127.0.0.1:{port}", tls=tls,
                        log=lambda m: None).start()
    try:
        s = zenoh.open(P.zenoh_config("client", connect=[f"tls/127.0.0.1:{port}"],
                                      tls={"root_ca_certificate": str(ca)}))
        try:
            h = wait_for(lambda: _try_status(P.ZenohTransport(s)), 10, "a reply over TLS")
            assert not h["ok"] and h["error"] == P.UNAUTHENTICATED
        finally:
            s.close()
    finally:
        coord.close()

