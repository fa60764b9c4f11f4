"""Probe: which remote queryables / liveliness subscribers a zenoh 1.x router ACL lets through.

Run: .venv/bin/python bench/zenoh_acl_probe.py current|denyall  (prints what a rogue client heard;
the measurement behind workers/zenohconf.py router_acl, issue 26 class 2)."""
import json, sys, time, socket, zenoh
def port():
    s = socket.socket(); s.bind(("127.0.0.1", 0)); p = s.getsockname()[1]; s.close(); return p
def cfg(mode, listen=None, connect=None, acl=None):
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    if listen: c.insert_json5("listen/endpoints", json.dumps(listen))
    if connect: c.insert_json5("connect/endpoints", json.dumps(connect))
    if acl: c.insert_json5("access_control", json.dumps(acl))
    return c
variant = sys.argv[1]
p = port(); ep = f"tcp/127.0.0.1:{p}"
rules = [{"id": "worker_calls", "permission": "allow", "flows": ["ingress", "egress"],
          "messages": ["query", "reply"], "key_exprs": ["hwm/rpc/**"]},
         {"id": "worker_tokens", "permission": "allow", "flows": ["ingress", "egress"],
          "messages": ["liveliness_token"], "key_exprs": ["hwm/worker/*"]}]
if variant == "denyall":
    acl = {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": [{"id": "all"}],
           "policies": [{"rules": [r["id"] for r in rules], "subjects": ["all"]}]}
else:  # the current rule
    rule = {"id": "r", "permission": "deny", "flows": ["ingress"], "messages": ["declare_queryable"], "key_exprs": ["hwm/rpc/**"]}
    acl = {"enabled": True, "default_permission": "allow", "rules": [rule], "subjects": [{"id": "all"}],
           "policies": [{"rules": ["r"], "subjects": ["all"]}]}
router = zenoh.open(cfg("router", listen=[ep], acl=acl))
heard = []
q1 = router.declare_queryable("hwm/rpc/status", lambda q: q.reply(q.key_expr, b"coord"))
tokens = []
lsub = router.liveliness().declare_subscriber("hwm/worker/*", lambda s: tokens.append(str(s.kind)), history=True)
rogue = zenoh.open(cfg("client", connect=[ep]))
rq = [rogue.declare_queryable(k, (lambda k: (lambda q: (heard.append(k), q.reply(q.key_expr, b"rogue"))))(k)) for k in ("**", "hwm/**", "hwm/rpc/*", "hwm/*/status")]
rsub = rogue.liveliness().declare_subscriber("**", lambda s: heard.append("liveliness:" + str(s.key_expr)), history=True)
worker = zenoh.open(cfg("client", connect=[ep]))
tok = worker.liveliness().declare_token("hwm/worker/w1")
time.sleep(1.0)
got = [r.ok.payload.to_bytes() for r in worker.get("hwm/rpc/status", payload=b"x", timeout=2.0, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE) if r.ok]
time.sleep(0.3)
print(variant, "worker got:", got, "rogue heard:", heard, "router saw tokens:", tokens)
for d in rq: d.undeclare()
rsub.undeclare(); tok.undeclare(); q1.undeclare(); lsub.undeclare()
worker.close(); rogue.close(); router.close()
