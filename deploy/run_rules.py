"""The launch rules of a run's roles that ``pbrl local``, ``pbrl launch``, ``pbrl resume`` and
``pbrl sweep`` share: where in the run folder a role writes, the seed each actor gets, which
roles a run on the learned reward needs and whether it needs an evaluator.

(The order roles start and stop in, and which ones the later ones wait for, is deploy/roles.py's
table.) ``sections`` below are a run's resolved role sections, as deploy.local.resolve gives them.
"""

from __future__ import annotations

from pathlib import Path

from pbrl.log.reader import RUN_LOG

# besides the router, recorder, learner and actors: the roles a run on the learned reward runs
LEARNED_REWARD_ROLES = ("reward-service", "labeler")


def log_file(run_dir: Path) -> Path:
    """The recorder's log (its first segment) in the run folder."""
    return run_dir / RUN_LOG


def config_file(run_dir: Path) -> Path:
    """The run's resolved config: the roles' --config and the log's metadata (--run-config)."""
    return run_dir / "config.yaml"


def reward_service_state_dir(run_dir: Path) -> Path:
    """The reward service's state folder (its journal) in the run folder."""
    return run_dir / "state" / "reward-service"


def policy_file(run_dir: Path) -> Path:
    """Where the learner saves its final policy (learner.save_weights)."""
    return run_dir / "policy_final.pb"


def actor_seed(actor_section_seed: int, run_seed: int, index: int) -> int:
    """The --seed of a run's ``index``-th actor: distinct per actor and per run seed."""
    return actor_section_seed * 1000 + run_seed * 100 + index


def learns_reward(sections: dict) -> bool:
    """Whether the learner trains on the reward model, so the run needs LEARNED_REWARD_ROLES."""
    return sections["learner"]["reward"] == "model"


def runs_evaluator(sections: dict) -> bool:
    """Whether the evaluator role evaluates the policies (not the learner itself, evaluate_in_loop)."""
    return not sections["learner"]["evaluate_in_loop"]
