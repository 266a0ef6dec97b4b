#!/usr/bin/env python3
"""The zenohd configuration of a secured RoVerFly cluster, from its host list.

    deploy/router-config.py deploy/cluster.toml > zenohd-secure.json5
    zenohd -c zenohd-secure.json5

The router listens on mutual TLS only and enforces access control, default deny, by the common
name of each process's certificate (deploy/make-certs.sh):

  learner        puts weights and stats, holds the `alive/learner` token, answers `info` and
                 `weights/latest`, receives every actor's trajectories and liveliness.
  actor-<id>     puts only `traj/<id>` and its own `alive/actor/<id>/*` token, asks `info` and
                 `weights/latest`, receives the weights.
  eval-<name>    receives weights and stats, asks `info` and `weights/latest`; nothing more.

Everything else is refused, the admin space (`@/**`) included, and the router's own admin
space and REST plugin are off. Adding an actor is one entry in `actors`; adding an evaluator
one entry in `evaluators`.

Flows are the router's: `ingress` is what a process sends into the router, `egress` what the
router passes on to it. A role gets each message kind only in the direction it needs.
"""

import json
import sys
import tomllib


def rule(rid, flow, messages, keys):
    return {
        "id": rid,
        "permission": "allow",
        "flows": [flow],
        "messages": messages,
        "key_exprs": keys,
    }


def role_rules(name, base, ingress, egress):
    """Rules of one role: {message: [key suffixes]} per direction."""
    out = []
    for flow, table in (("ingress", ingress), ("egress", egress)):
        for msg, suffixes in table.items():
            out.append(
                rule(f"{name}-{flow}-{msg}", flow, [msg], [f"{base}/{s}" for s in suffixes])
            )
    return out


def config(c):
    prefix = c.get("prefix", "roverfly")
    run = c.get("run", "*")
    base = f"{prefix}/{run}"
    for k in ("ca", "certificate", "private_key"):
        if k not in c:
            sys.exit(f"cluster file: `{k}` is missing (the router's TLS files)")
    listen = c.get("listen", "tls/0.0.0.0:7447")
    if not (isinstance(listen, str) and listen.startswith("tls/")):
        sys.exit(f"cluster file: `listen` must be a tls/ endpoint (got {listen!r}): the router "
                 "listens on mutual TLS only")
    actors = c.get("actors", [])
    evaluators = c.get("evaluators", [])
    if not all(isinstance(a, int) and a >= 0 for a in actors):
        sys.exit("cluster file: `actors` is a list of actor ids (non-negative integers)")
    if not all(isinstance(e, str) and e.replace("_", "").isalnum() for e in evaluators):
        sys.exit("cluster file: `evaluators` is a list of names (letters, digits, '_')")

    rules, subjects, policies = [], [], []

    def add(name, cn, rs):
        rules.extend(rs)
        subjects.append({"id": name, "cert_common_names": [cn], "link_protocols": ["tls"]})
        policies.append({"id": f"{name}-policy", "rules": [r["id"] for r in rs], "subjects": [name]})

    learner_asks = ["info", "weights/latest"]
    add(
        "learner",
        "learner",
        role_rules(
            "learner",
            base,
            ingress={
                "put": ["weights", "stats/learner"],
                "declare_subscriber": ["traj/*"],
                "declare_queryable": learner_asks,
                "reply": learner_asks,
                "liveliness_token": ["alive/learner"],
                "declare_liveliness_subscriber": ["alive/actor/**"],
                "liveliness_query": ["alive/actor/**"],
            },
            egress={
                "put": ["traj/*"],
                "query": learner_asks,
                "declare_subscriber": ["weights", "stats/learner"],
                "liveliness_token": ["alive/actor/**"],
                "reply": ["alive/actor/**"],
            },
        ),
    )
    for a in actors:
        name = f"actor-{a}"
        add(
            name,
            name,
            role_rules(
                name,
                base,
                ingress={
                    "put": [f"traj/{a}"],
                    "declare_subscriber": ["weights"],
                    "query": learner_asks,
                    "liveliness_token": [f"alive/actor/{a}/*"],
                },
                egress={
                    "put": ["weights"],
                    "reply": learner_asks,
                    # The learner's subscriber is declared on traj/*: an actor that is not
                    # told of it sends nothing.
                    "declare_subscriber": ["traj/*"],
                    "declare_queryable": learner_asks,
                },
            ),
        )
    for e in evaluators:
        name = f"eval-{e}"
        add(
            name,
            name,
            role_rules(
                name,
                base,
                ingress={
                    "declare_subscriber": ["weights", "stats/learner"],
                    "query": learner_asks,
                },
                egress={
                    "put": ["weights", "stats/learner"],
                    "reply": learner_asks,
                    "declare_queryable": learner_asks,
                },
            ),
        )

    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "adminspace": {"enabled": False, "permissions": {"read": False, "write": False}},
        "plugins_loading": {"enabled": False},
        "transport": {
            "link": {
                "tx": {"lease": int(c.get("lease_ms", 1000))},
                "tls": {
                    "root_ca_certificate": c["ca"],
                    "listen_certificate": c["certificate"],
                    "listen_private_key": c["private_key"],
                    "enable_mtls": True,
                    "close_link_on_expiration": True,
                },
            }
        },
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        },
    }


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    with open(sys.argv[1], "rb") as f:
        c = tomllib.load(f)
    out = config(c)
    print("// Generated by deploy/router-config.py from " + sys.argv[1] + "; do not edit.")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
