"""zenoh configuration of the coordinator's router and the workers' client sessions."""
from __future__ import annotations

import ipaddress
import json
from pathlib import Path
from typing import Any


def zenoh_config(mode: str, *, listen: list[str] | None = None, connect: list[str] | None = None,
                 auth: tuple[str, str] | None = None, auth_dictionary: Path | None = None,
                 tls: dict[str, str] | None = None, private_rpc_ns: str | None = None):
    """A zenoh Config: scouting off (no multicast surprises), explicit endpoints only.

    ``private_rpc_ns`` (a router's): zenoh's access control denies remote sessions everything but
    what a worker does (``router_acl``), so only the router's own session (the coordinator's)
    answers queries. Replies are sealed as well (``auth.Envelope``)."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(connect))
    if auth is not None:
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(auth[0]))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(auth[1]))
    if auth_dictionary is not None:
        c.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(auth_dictionary)))
    for k, v in (tls or {}).items():  # e.g. listen_private_key, listen_certificate, root_ca_certificate
        c.insert_json5(f"transport/link/tls/{k}", json.dumps(str(v)))
    if private_rpc_ns is not None:
        c.insert_json5("access_control", json.dumps(router_acl(private_rpc_ns)))
    return c


def router_acl(ns: str) -> dict[str, Any]:
    """zenoh 1.x access control that denies by default: a remote session may only query the RPC
    keys (and get the replies) and declare its worker liveliness token. A deny rule for queryables
    under ``<ns>/rpc/**`` is not enough: zenoh matches a declaration against it by inclusion, so a
    queryable on ``**`` or ``<ns>/rpc/*`` passed it and heard every request (measured, 1.10.2);
    with nothing allowed, every declare_queryable (and subscriber) of a remote session is refused."""
    rules = [{"id": "worker_calls", "permission": "allow", "flows": ["ingress", "egress"],
              "messages": ["query", "reply"], "key_exprs": [f"{ns}/rpc/*"]},
             {"id": "worker_tokens", "permission": "allow", "flows": ["ingress", "egress"],
              "messages": ["liveliness_token"], "key_exprs": [f"{ns}/worker/*"]}]
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": [{"id": "every_remote_session"}],  # no attribute: matches every session
            "policies": [{"rules": [r["id"] for r in rules], "subjects": ["every_remote_session"]}]}


def endpoint_host_port(endpoint: str) -> tuple[str, int]:
    """``tcp/127.0.0.1:7447`` -> ("127.0.0.1", 7447)."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    return host.strip("[]"), int(port.split("#")[0])


def is_loopback(host: str) -> bool:
    """``localhost`` or a loopback IP address (parsed: ``127.evil.com`` is a host name, not loopback)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
