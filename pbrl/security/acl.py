"""Who may do what on a run's bus: the router's zenoh ``access_control``, made from the grants of
pbrl.roles' table.

A grant (pbrl.roles.Grant) says, per role, which keys under ``pbrl/<run>/`` it puts, subscribes
to, queries and answers (``{id}`` is the process's own id). Every role also puts its own status on
``status/<role>/{id}``, holds the liveliness token there, and may read who is alive. The router
(``pbrl router --acl CERTDIR``) admits only certificates from the run's CA and applies, per
certificate (common name ``ROLE/ID``, pbrl.security.certs), the zenoh rules these grants become, denying
everything else: an actor's key can put ``traj/<its id>`` and nothing a learner or a labeler puts.

A grant on key K also covers zenoh's own traffic under ``K/@adv/**`` (the caches of pbrl's
publishers, which late subscribers such as a restarted recorder query, their heartbeats and the
liveliness tokens that announce them), in the direction of the grant. Labelers may use their id
and ``<id>.<name>`` (the page's annotators).
"""

from __future__ import annotations

from pbrl.bus import topics as T
from pbrl.roles import ID, ROLES, Grant
from pbrl.security.certs import Identity, issued

# every role, in addition to its grant
OWN_STATUS = T.status_key("{role}", ID)
READ_STATUS = T.STATUS_ALL


def grant(role: str) -> Grant:
    try:
        return ROLES[role].grant
    except KeyError:
        raise ValueError(f"no grant for role {role!r}: roles are {', '.join(ROLES)}") from None


def _fill(key: str, role: str, process_id: str) -> str:
    return key.replace("{role}", role).replace(ID, process_id)


def _abs(keys, run: str) -> list[str]:
    return [f"{T.ROOT}/{run}/{k}" for k in keys]


def _adv(keys) -> list[str]:
    return [f"{k}/@adv/**" for k in keys]


# What the router sends a member is not filtered by key: a member receives only what it declared
# (subscriptions, queries, queryables: checked on the way in, above), from members whose every
# put, reply and declaration was checked on the way in. (zenoh 1.10 checks a message on the way
# out against the key prefix the receiving session declared, not the full key.)
EGRESS = {"id": "deliver", "permission": "allow", "flows": ["egress"],
          "messages": ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                       "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
          "key_exprs": ["**"]}


def rules_for(ident: Identity, run: str = "*") -> list[dict]:
    """The zenoh ACL rules (allow) of one identity, ids prefixed by its common name."""
    g = grant(ident.role)
    fill = lambda keys: _abs([_fill(k, ident.role, ident.id) for k in keys], run)  # noqa: E731
    put = fill((*g.put, OWN_STATUS))
    sub, query, serve = fill(g.subscribe), fill(g.query), fill(g.serve)
    status = fill((OWN_STATUS,))
    read_status = fill((READ_STATUS,))
    rules = [
        # a cached publisher's cache answers late subscribers with the samples' own keys
        ("put", ["put", "delete", "reply"], put),
        ("serve", ["declare_queryable", "reply"], serve),
        ("token", ["liveliness_token"], status),
        ("subscribe", ["declare_subscriber"], sub),
        ("query", ["query"], query),
        ("members", ["liveliness_query", "declare_liveliness_subscriber"], read_status),
        # zenoh.ext under K/@adv/**: a cached publisher's heartbeats, cache and announcement; a
        # subscriber's heartbeat subscription, history queries and watch for publishers
        ("cache", ["put", "declare_queryable", "reply", "liveliness_token"], _adv(put)),
        ("history", ["declare_subscriber", "query", "liveliness_query",
                     "declare_liveliness_subscriber"], _adv(sub)),
    ]
    return [{"id": f"{ident.common_name}:{name}", "permission": "allow", "flows": ["ingress"],
             "messages": messages, "key_exprs": keys}
            for name, messages, keys in rules if keys]


def access_control(identities: list[Identity], run: str = "*") -> dict:
    """zenoh's ``access_control`` for a run's router: each identity's rules, the rest denied."""
    rules, subjects, policies = [EGRESS], [], []
    for ident in identities:
        if ident.role == "router":
            continue
        own = rules_for(ident, run)
        rules += own
        subjects.append({"id": ident.common_name, "cert_common_names": [ident.common_name]})
        policies.append({"id": ident.common_name, "rules": [EGRESS["id"], *(r["id"] for r in own)],
                         "subjects": [ident.common_name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def access_control_from(certdir: str, run: str = "*") -> dict:
    """The router's access control for every certificate issued in ``certdir``."""
    return access_control(issued(certdir), run)
