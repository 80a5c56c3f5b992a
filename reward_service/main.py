"""pbrl reward-service: the ensemble reward model of a run.

    pbrl reward-service --run RUN [--id reward-service] [--state-dir DIR] [--resume-from LOG]
                        [--config FILE] [--set KEY=VALUE ...]

Cuts the actors' trajectory chunks (traj/*) into a pool of segments, selects pairs to ask about
with an acquisition function over the ensemble, hands them to labelers under a lease
(queryable queries/next/<labeler_id>, parameter ``lease_s=<seconds>``, at most max_lease_s, at most
max_leases_per_labeler live at once), acknowledges their labels (labels/* -> acks/<labeler_id>;
refused unless published by that labeler's process: its process id or <process id>.<name>), trains the ensemble and publishes each new version on
reward/model (and serves it on reward/latest). The queryable reward/predict returns normalised
per-member rewards, their mean and std for a batch of (obs, action).

Every issued query and accepted label is in --state-dir (default state/<run>/<id>) before it is
acknowledged: a killed service restarted with the same directory loses nothing it acknowledged.
With --resume-from, a new state directory is first written from a logged run's queries, labels
and last model (``pbrl resume``). Settings: the ``reward_service:`` section of --config (see
reward_service/config.py).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from pbrl import devices
from pbrl.bus.session import Bus
from pbrl.config import bus_config_from_args
from pbrl.process import EXIT_STOP_RUN, StopSignal, role_config, role_parser
from pbrl.log.reader import LogError
from reward_service.config import RewardServiceConfig
from reward_service.resume import seed_state_from_log
from reward_service.service import ROLE, RewardService, check_online
from reward_service.store import JournalDamaged, StateError, StateStore


def main(argv: list[str] | None = None) -> int:
    parser = role_parser(ROLE, __doc__, default_id=ROLE)
    parser.add_argument("--state-dir", help="directory of the durable queries, labels and model "
                                            "(default state/<run>/<id>)")
    parser.add_argument("--resume-from", metavar="LOG",
                        help="first write a new state directory from this run's log (pbrl resume)")
    args = parser.parse_args(argv)
    cfg = role_config(args, "reward_service", RewardServiceConfig)
    check_online(cfg)                                               # refused here, before the bus,
    device = devices.resolve(cfg.device, "reward_service.device")  # as a device it cannot use
    torch.set_num_threads(cfg.torch_threads)
    state_dir = Path(args.state_dir) if args.state_dir else Path("state") / args.run / args.id
    try:
        if args.resume_from:
            seed_state_from_log(args.resume_from, state_dir)
        store = StateStore(state_dir)
    except LogError as exc:  # a restart would meet the same log
        print(f"pbrl {ROLE}: error: --resume-from: {exc}", file=sys.stderr)
        return EXIT_STOP_RUN
    except StateError as exc:
        print(f"pbrl {ROLE}: error: {exc}", file=sys.stderr)
        return EXIT_STOP_RUN if isinstance(exc, JournalDamaged) else 2
    stop = StopSignal()
    try:
        # announce only once every queryable is declared, so a peer that sees us can ask at once
        with Bus(bus_config_from_args(args), args.run, ROLE, args.id, announce=False) as bus:
            service = RewardService(cfg, bus, store)
            bus.announce()
            print(f"{ROLE} {args.id} ready: run {args.run}, state {state_dir}, device {device}", flush=True)
            service.run(stop)
    finally:
        store.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
