"""The policy learners by name, and what the rest of a run needs to know of each.

The learner's algorithm classes (learner/learner.py's ``ALGORITHMS``) and their hyperparameter
sections (learner/config.py, a section named as the learner) register against these names; a
policy's spec names its learner, so an actor builds the network this table gives it
(pbrl/nets/policy.py's ``NETWORKS``), and pbrl/bus/validate.py refuses a spec naming another.
``pbrl local`` reads whether a learner takes discrete actions and random seed steps. Light (no
torch, no gymnasium): deploy/ reads it.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PolicyLearner:
    network: str                 # its policy network for continuous (Box) actions
    discrete_network: str = ""   # its policy network for discrete actions; "": it takes none
    seed_steps: bool = False     # actors take random steps before its first update (off-policy warm-up)
    log_probs: bool = False      # actors send the acting policy's log-probabilities with their chunks

    @property
    def discrete_actions(self) -> bool:
        return bool(self.discrete_network)

    def network_for(self, discrete: bool) -> str:
        return self.discrete_network if discrete else self.network


POLICY_LEARNERS: dict[str, PolicyLearner] = {
    "sac": PolicyLearner(network="squashed_gaussian", seed_steps=True),
    "ppo": PolicyLearner(network="gaussian", discrete_network="categorical", log_probs=True),
}


def policy_learner(name: str) -> PolicyLearner:
    """The learner called ``name``; ValueError naming the others."""
    try:
        return POLICY_LEARNERS[name]
    except KeyError:
        raise ValueError(f"algo {name!r} is not one of {', '.join(POLICY_LEARNERS)}") from None


def discrete_learners() -> list[str]:
    """The learners that take discrete actions."""
    return [name for name, learner in POLICY_LEARNERS.items() if learner.discrete_actions]
