"""pbrl actor: step gymnasium environments with the newest policy and publish trajectory chunks.

    pbrl actor --run RUN --env HalfCheetah-v5 --num-envs 2 [--id actor-0] [--seed-steps 5000]

Config section ``actor:`` (keys of ActorConfig); flags override it.
"""

from __future__ import annotations

import logging

from actors.actor import Actor
from actors.config import ActorConfig
from pbrl.bus.session import Bus, BusClosed
from pbrl.config import bus_config_from_args
from pbrl.process import StopSignal, role_config, role_parser

log = logging.getLogger(__name__)


def main(argv: list[str]) -> int:
    parser = role_parser("actor", __doc__, default_id="actor-0")
    parser.add_argument("--env", help="gymnasium environment id (default HalfCheetah-v5)")
    parser.add_argument("--num-envs", type=int, help="environments stepped by this actor")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--seed-steps", type=int, help="random actions for the first steps")
    parser.add_argument("--chunk-steps", type=int, help="steps per chunk (default 64)")
    parser.add_argument("--max-steps", type=int, help="stop after this many env steps")
    args = parser.parse_args(argv)
    cfg = role_config(args, "actor", ActorConfig, env=args.env, num_envs=args.num_envs,
                      seed=args.seed, seed_steps=args.seed_steps, chunk_steps=args.chunk_steps,
                      max_steps=args.max_steps)
    stop = StopSignal()
    with Bus(bus_config_from_args(args), args.run, role="actor", process_id=args.id) as bus:
        actor = Actor(bus, cfg)
        log.info("actor %s: %d x %s", args.id, cfg.num_envs, cfg.env)
        try:
            actor.run(stop)
        except BusClosed:
            pass
    return 0
