"""Start a reward service where a logged run left off (``pbrl resume``).

The log holds every query the old service issued, every label it accepted and its last model
version; written into a new state directory they are what the service would have journaled, so it
starts with the old label count and budget and keeps counting model versions.
"""

from __future__ import annotations

from pathlib import Path

from pbrl.bus import topics as T
from pbrl.bus.schema import encode
from pbrl.log.labels import read_labels
from pbrl.log.reader import LogReader
from reward_service.store import LABEL, QUERY, StateStore


def seed_state_from_log(log_path: str, state_dir: str | Path) -> int:
    """Write the queries, accepted labels, last model and env steps of the log at ``log_path``
    into ``state_dir``; returns the labels carried over. A state directory whose journal holds
    records already is left as it is: the resumed service restarted, and its own journal is newer."""
    store = StateStore(state_dir)
    try:
        if store.records:
            return 0
        logged = read_labels(log_path)
        with LogReader(log_path) as log:
            env_steps = sum(m.msg.obs.shape[0] for m in log.messages([T.TRAJ_ALL]))
        if logged.online is not None:
            store.save_model(encode(logged.online.to_snapshot()))
        store.save_env_steps(env_steps)
        # the journal last: once it holds records, the seeding is complete
        records = [(QUERY, encode(q)) for q in logged.queries.values()]
        records += [(LABEL, encode(label)) for label in logged.label_msgs.values()]
        store.append(records, sync=True)
    finally:
        store.close()
    return len(logged.label_msgs)
