"""Every role that joins a run's bus, and what it may do there: the one table of role names.

The router's access control (pbrl.security.acl) is made from the grants, a certificate can be
issued for exactly these roles (pbrl.security.certs), and deploy/roles.py adds how each role that
is a run's process is started and stopped, for exactly those names.

A grant says which keys under ``pbrl/<run>/`` (pbrl.bus.topics) a role puts, subscribes to,
queries and answers; ``{id}`` is the process's own id. Every role also puts its own status on
``status/<role>/{id}``, holds the liveliness token there, and may read who is alive.
"""

from __future__ import annotations

from dataclasses import dataclass

from pbrl.bus import topics as T

ID = "{id}"       # the process's own id, in a grant's keys


@dataclass(frozen=True)
class Grant:
    put: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()


@dataclass(frozen=True)
class BusRole:
    grant: Grant
    process: bool = True   # one of a run's processes (deploy/roles.py runs it); False: a client


ROLES: dict[str, BusRole] = {
    "router": BusRole(Grant()),
    "recorder": BusRole(Grant(put=(T.metrics_key(ID),), subscribe=(T.EVERYTHING,))),
    "learner": BusRole(Grant(put=(T.POLICY_WEIGHTS, T.FLOW_CREDITS, T.metrics_key(ID)),
                             subscribe=(T.TRAJ_ALL, T.REWARD_MODEL), query=(T.REWARD_LATEST,),
                             serve=(T.POLICY_LATEST,))),
    "evaluator": BusRole(Grant(put=(T.metrics_key(ID),), subscribe=(T.POLICY_WEIGHTS, T.REWARD_MODEL),
                               query=(T.POLICY_LATEST, T.REWARD_LATEST))),
    "actor": BusRole(Grant(put=(T.traj_key(ID), T.metrics_key(ID)),
                           subscribe=(T.POLICY_WEIGHTS, T.FLOW_CREDITS), query=(T.POLICY_LATEST,))),
    "reward-service": BusRole(Grant(put=(T.REWARD_MODEL, T.QUERIES_ISSUED, T.ACKS_ALL, T.metrics_key(ID)),
                                    subscribe=(T.TRAJ_ALL, T.LABELS_ALL),
                                    serve=(T.REWARD_PREDICT, T.REWARD_LATEST, T.QUERIES_NEXT_ALL))),
    # its id and <id>.<name> (the page's annotators)
    "labeler": BusRole(Grant(put=(T.labels_key(ID), T.labels_key(T.names_of(ID))),
                             subscribe=(T.acks_key(ID), T.acks_key(T.names_of(ID))),
                             query=(T.queries_next_key(ID), T.queries_next_key(T.names_of(ID))))),
    # pbrl local's and pbrl launch's status display
    "supervisor": BusRole(Grant(subscribe=(T.METRICS_ALL,)), process=False),
    # dashboards, pbrl tensorboard --run: reads everything, changes nothing
    "observer": BusRole(Grant(subscribe=(T.EVERYTHING,),
                              query=(T.POLICY_LATEST, T.REWARD_LATEST, T.REWARD_PREDICT)), process=False),
}

PROCESS_ROLES = tuple(name for name, role in ROLES.items() if role.process)
