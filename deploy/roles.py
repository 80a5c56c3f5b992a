"""How each role of a run runs as a process, in one place: the supervisor, ``pbrl local`` and
``pbrl launch`` all read this table. Its names are exactly pbrl.roles' process roles (whose grants
the router enforces and whose certificates ``pbrl certs`` issues).

A role's config class is named by its path and imported only when asked for, from the role's
light ``config`` module (no torch, no gymnasium), so nothing here loads a role.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from pbrl.roles import PROCESS_ROLES


@dataclass(frozen=True)
class Role:
    command: str              # the pbrl command that runs it
    start_order: int          # lower starts first
    stop_order: int           # lower stops first
    waits_alive: bool = False  # the roles after it start only once it holds its liveliness token
    final: bool = False       # the run ends when every final role has exited with status 0
    section: str = ""         # its section of a run's config; "" = none
    config_class: str = ""    # "module:Class" of that section's dataclass

    def config_type(self) -> type:
        module, name = self.config_class.split(":")
        return getattr(importlib.import_module(module), name)


# Stop order: what produces data, then what consumes it, the recorder after all of them.
ROLES = {
    "router": Role("router", start_order=0, stop_order=3),
    "recorder": Role("record", start_order=1, stop_order=2, waits_alive=True),
    "reward-service": Role("reward-service", start_order=2, stop_order=1, waits_alive=True,
                           section="reward_service",
                           config_class="reward_service.config:RewardServiceConfig"),
    "learner": Role("learner", start_order=3, stop_order=1, waits_alive=True, final=True,
                    section="learner", config_class="learner.config:LearnerConfig"),
    # reads the learner's section (learner.config.EvaluatorConfig: env, seed, reward, eval_every_steps,
    # eval_episodes); exits after the learner's final policy: the run ends when both have finished.
    # The learner starts once it holds its token, which it declares once subscribed: it has then
    # subscribed before the actors (which wait for the learner) take a step, so the first policy it
    # evaluates is the untrained one, and no final policy can be put before it listens (a learner
    # that finished in seconds under load once left it waiting for a policy that had gone by).
    "evaluator": Role("evaluator", start_order=2, stop_order=1, waits_alive=True, final=True),
    "labeler": Role("labeler", start_order=4, stop_order=0,
                    section="labeler", config_class="labeler.config:LabelerConfig"),
    "actor": Role("actor", start_order=5, stop_order=0,
                  section="actor", config_class="actors.config:ActorConfig"),
}
if set(ROLES) != set(PROCESS_ROLES):
    raise ImportError(f"deploy.roles' ROLES {sorted(ROLES)} are not pbrl.roles' process roles "
                      f"{sorted(PROCESS_ROLES)}")
# a child whose role is not in ROLES (a test's stand-in process) stops with the consumers
DEFAULT_STOP_ORDER = 1


def config_sections() -> dict[str, type]:
    """Config section -> its dataclass, for every role that has a section."""
    return {role.section: role.config_type() for role in ROLES.values() if role.section}
