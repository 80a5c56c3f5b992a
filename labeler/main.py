"""Answer the reward service's preference queries, with a scripted teacher or a person.

    pbrl labeler --run RUN --teacher oracle                 # or stochastic|myopic|mistake|skip|equal
    pbrl labeler --run RUN --teacher mistake --set epsilon=0.2 --set seed=3
    pbrl labeler --run RUN --teacher human --port 8000      # the labeling page on 127.0.0.1:8000
    pbrl labeler --run RUN --teacher human --instructions "prefer the clip that hops forward faster"

A scripted labeler pulls a query (leased to it), labels it from the environment reward carried in
the segments and publishes the Label on labels/<id>; the reward service acks each one. Settings
come from the ``labeler:`` section of --config, then --set, then the flags here.

The human page serves several annotators at once: each gives a name and labels as
``<id>.<name>``, holding its own leases. Binding --host to anything but loopback requires a
token (--token, or one is generated) that the page asks for; it is written to --token-file
(default ./<id>.token, mode 0600), never printed. Off loopback the page is HTTPS only: with
--tls-cert/--tls-key, or the labeler's own certificate in --certs DIR when it names the host
(pbrl certs issue DIR --role labeler --id ID --host ADDRESS); --insecure-http allows plain HTTP
where no certificate is usable. The page's URL is printed at start.
"""

from __future__ import annotations

import logging
import time

from pbrl.bus.session import Bus, BusClosed
from pbrl.config import ConfigError, bus_config_from_args
from pbrl.process import StopSignal, role_config, role_parser
from pbrl.bus.schema import Choice, ProcessStatus
from pbrl.bus.topics import check_name

from labeler.config import TEACHERS, LabelerConfig
from labeler.queries import QueryDesk
from labeler.teachers import Teacher

log = logging.getLogger("labeler")

_ID_TEMPLATE = "labeler-TEACHER"


def run_scripted(bus: Bus, cfg: LabelerConfig, labeler_id: str, stop: StopSignal,
                 acks_file: str | None = None) -> dict[str, int]:
    """Label queries until stopped (or ``max_labels`` are accepted); returns the counts."""
    teacher = Teacher(cfg)
    desk = QueryDesk(bus, acks_file)
    counts = {"sent": 0, "accepted": 0, "refused": 0, "unacked": 0}
    try:
        while not stop.is_set() and not (cfg.max_labels and counts["accepted"] >= cfg.max_labels):
            query = desk.pull(labeler_id, cfg.lease_s, cfg.query_timeout_s)
            if query is None:
                stop.wait(cfg.poll_s)
                continue
            arrived = time.monotonic()
            try:
                choice = teacher.label(query)
            except ValueError as exc:
                log.warning("declining query %s: %s", query.query_id, exc)
                choice = Choice.SKIP
            except Exception as exc:  # a query no check foresaw: counted, declined, the labeler goes on
                bus.refusals.error(bus.topics.queries_next(labeler_id), exc)
                choice = Choice.SKIP
            desk.answer(labeler_id, cfg.teacher, query, choice, time.monotonic() - arrived)
            counts["sent"] += 1
            ack = desk.wait_ack(labeler_id, query.query_id, cfg.ack_timeout_s)
            if ack is None:
                counts["unacked"] += 1
                log.warning("no ack for query %s within %g s: is the reward service running?",
                            query.query_id, cfg.ack_timeout_s)
            elif ack.accepted:
                counts["accepted"] += 1
            else:
                counts["refused"] += 1
                log.warning("label for %s refused: %s", query.query_id, ack.reason)
    finally:
        desk.close()
        teacher.close()
    return counts


def main(argv: list[str] | None = None) -> int:
    parser = role_parser("labeler", __doc__, default_id=_ID_TEMPLATE)
    parser.add_argument("--teacher", choices=TEACHERS, help="who labels (default oracle)")
    parser.add_argument("--seed", type=int, help="seed of the scripted teacher's randomness")
    parser.add_argument("--host", help="human page: address to bind (default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="human page: port (default 8000; 0 picks a free one)")
    parser.add_argument("--token", help="human page: token the page must send (required off loopback)")
    parser.add_argument("--token-file", metavar="FILE",
                        help="human page: where the token is written, mode 0600 (default ./ID.token)")
    parser.add_argument("--tls-cert", metavar="FILE", help="human page: HTTPS certificate (PEM)")
    parser.add_argument("--tls-key", metavar="FILE", help="human page: the certificate's private key")
    parser.add_argument("--insecure-http", action="store_true", default=None,
                        help="human page: allow plain HTTP off loopback when no certificate is usable")
    parser.add_argument("--instructions", help="human page: the task, shown to annotators above the "
                                               "clips (e.g. \"prefer the clip that hops forward faster\")")
    parser.add_argument("--max-labels", type=int, help="stop after this many accepted labels")
    parser.add_argument("--acks-file", help="scripted: append each accepted ack to this JSONL file")
    args = parser.parse_args(argv)
    cfg = role_config(args, "labeler", LabelerConfig, teacher=args.teacher, seed=args.seed,
                      host=args.host, port=args.port, token=args.token, max_labels=args.max_labels,
                      instructions=args.instructions, token_file=args.token_file,
                      tls_cert=args.tls_cert, tls_key=args.tls_key, insecure_http=args.insecure_http)
    labeler_id = f"labeler-{cfg.teacher}" if args.id == _ID_TEMPLATE else args.id
    try:
        check_name("labeler id (--id)", labeler_id)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    stop = StopSignal()
    with Bus(bus_config_from_args(args), args.run, "labeler", labeler_id) as bus:
        bus.status(ProcessStatus.RUNNING, teacher=cfg.teacher)
        try:
            if cfg.teacher == "human":
                from labeler.web.server import serve

                serve(bus, cfg, labeler_id, stop)
            else:
                counts = run_scripted(bus, cfg, labeler_id, stop, args.acks_file)
                log.info("%s (%s): %s", labeler_id, cfg.teacher,
                         ", ".join(f"{k} {v}" for k, v in counts.items()))
        except BusClosed:
            pass
    return 0
