"""pbrl learner: train SAC or PPO on the actors' trajectory chunks and publish policy weights.

    pbrl learner --run RUN --algo sac --env HalfCheetah-v5 [--total-env-steps 100000]

Config section ``learner:`` (LearnerConfig keys, with ``sac:`` and ``ppo:`` sub-sections);
``--set sac.batch_size=128`` overrides one key; flags override both.
"""

from __future__ import annotations

import logging

from learner.config import LearnerConfig
from learner.learner import ALGORITHMS, Learner
from pbrl.bus.session import Bus, BusClosed
from pbrl.config import bus_config_from_args
from pbrl.process import StopSignal, role_config, role_parser

log = logging.getLogger(__name__)


def main(argv: list[str]) -> int:
    parser = role_parser("learner", __doc__)
    parser.add_argument("--algo", choices=sorted(ALGORITHMS))
    parser.add_argument("--env", help="gymnasium environment id (default HalfCheetah-v5)")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--total-env-steps", type=int, help="stop after this many env steps")
    args = parser.parse_args(argv)
    cfg = role_config(args, "learner", LearnerConfig, algo=args.algo, env=args.env, seed=args.seed,
                      total_env_steps=args.total_env_steps)
    stop = StopSignal()
    with Bus(bus_config_from_args(args), args.run, role="learner", process_id=args.id) as bus:
        learner = Learner(bus, cfg)
        log.info("learner %s: %s on %s", args.id, cfg.algo, cfg.env)
        try:
            learner.run(stop)
        except BusClosed:
            pass
        print(f"learner done: {learner.env_steps} env steps, {learner.updates} updates"
              + (f", eval return {learner.last_eval}" if learner.last_eval is not None else ""), flush=True)
    return 0
