"""Named method presets: the switches each paper used, for ``pbrl local --method NAME``.

A preset is a function of the run's size (env steps, the random seed steps) returning role
sections; ``pbrl local`` merges them over its profile, below the config
file, --set and flags, and saves the result (with ``local.method``) in the run's config.yaml.

    sac              SAC on the environment's reward: the reference every preference run is read against
    pebble           PEBBLE (Lee et al. 2021): unsupervised state-entropy pre-training, the first
                     queries after it, disagreement queries, the buffer relabeled per model, the
                     critics reset once the learned reward takes over
    pebble-nopretrain  the same without pre-training (pbrl's default before pre-training existed)
    rune             PEBBLE + RUNE's exploration bonus β_t · r̂_std (Liang et al. 2022)
    qpa              PEBBLE + QPA (Hu et al. 2024): queries from the last 10 episodes, half of
                     each SAC batch from those episodes' transitions, temporal-crop augmentation
    prefppo          PPO on r̂ (Christiano et al. 2017) with observation and reward normalisation
                     and value re-fitting on each new reward model
    surf             PEBBLE + SURF (Park et al. 2022): pseudo-labels for confident unlabelled
                     pairs (τ 0.99, 4 per labelled pair), segments of 55 steps cropped to 45-55
    rime             PEBBLE + RIME (Cheng et al. 2024): labels trusted, flipped or left out by
                     their KL to the ensemble's prediction (its warm start on the state-entropy
                     reward, reward_service.rime_warm_start_steps, is off: measured on Pendulum it
                     inverted the reward learned from 60 labels, see BENCHMARKS.md)
"""

from __future__ import annotations

from typing import Callable

# PEBBLE's pre-training is 9,000 steps of BPref's 500k-1M; short runs here give it a tenth
UNSUP_MAX = 9000
UNSUP_SHARE = 0.1


def _unsup_steps(steps: int) -> int:
    return min(UNSUP_MAX, int(steps * UNSUP_SHARE))


def sac(steps: int, learning_starts: int) -> dict:
    return {"learner": {"algo": "sac", "reward": "env"}}


def pebble_nopretrain(steps: int, learning_starts: int) -> dict:
    return {"learner": {"algo": "sac", "reward": "model", "relabel": "buffer", "sac": {"unsup_steps": 0}},
            "reward_service": {"acquisition": "disagreement"}}


def pebble(steps: int, learning_starts: int) -> dict:
    unsup = _unsup_steps(steps)
    return {"learner": {"algo": "sac", "reward": "model", "relabel": "buffer",
                        "sac": {"unsup_steps": unsup, "unsup_k": 5, "reset_critic": True}},
            "reward_service": {"acquisition": "disagreement", "first_round_steps": learning_starts + unsup}}


def rune(steps: int, learning_starts: int) -> dict:
    preset = pebble(steps, learning_starts)
    preset["learner"]["sac"].update({"rune_beta0": 0.05, "rune_decay": 1e-5})
    return preset


def qpa(steps: int, learning_starts: int) -> dict:
    episodes = 10
    preset = pebble(steps, learning_starts)
    preset["learner"]["sac"].update({"hybrid_fraction": 0.5, "hybrid_recent_episodes": episodes})
    preset["reward_service"].update({"acquisition": "near_on_policy", "near_on_policy_episodes": episodes,
                                     "crop_min": 40, "crop_max": 50})
    return preset


def prefppo(steps: int, learning_starts: int) -> dict:
    return {"learner": {"algo": "ppo", "reward": "model",
                        "ppo": {"obs_norm": True, "reward_norm": True, "value_refit_epochs": 5}},
            "reward_service": {"acquisition": "disagreement"}}


def surf(steps: int, learning_starts: int) -> dict:
    preset = pebble(steps, learning_starts)
    preset["reward_service"].update({"surf": True, "surf_ratio": 4, "surf_tau": 0.99, "surf_weight": 1.0,
                                     "segment_length": 55, "crop_min": 45, "crop_max": 55})
    return preset


def rime(steps: int, learning_starts: int) -> dict:
    preset = pebble(steps, learning_starts)
    preset["reward_service"].update({"rime": True})
    return preset


METHODS: dict[str, Callable[[int, int], dict]] = {
    "sac": sac, "pebble": pebble, "pebble-nopretrain": pebble_nopretrain, "rune": rune, "qpa": qpa,
    "prefppo": prefppo, "surf": surf, "rime": rime}


def algo_of(method: str) -> str:
    """The policy learner (pbrl.algorithms' POLICY_LEARNERS) that ``method`` trains."""
    return METHODS[method](1, 0)["learner"]["algo"]


def methods_training(algos: list[str]) -> list[str]:
    """The presets that train one of ``algos``."""
    return [name for name in METHODS if algo_of(name) in algos]
