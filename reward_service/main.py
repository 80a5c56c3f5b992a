"""pbrl reward-service: the ensemble reward model of a run.

    pbrl reward-service --run RUN [--id reward-service] [--state-dir DIR] [--config FILE] [--set KEY=VALUE ...]

Cuts the actors' trajectory chunks (traj/*) into a pool of segments, selects pairs to ask about
with an acquisition function over the ensemble, hands them to labelers under a lease
(queryable queries/next, parameters ``labeler=<id>&lease_s=<seconds>``), acknowledges their
labels (labels/* -> acks/<labeler_id>), trains the ensemble and publishes each new version on
reward/model (and serves it on reward/latest). The queryable reward/predict returns normalised
per-member rewards, their mean and std for a batch of (obs, action).

Every issued query and accepted label is in --state-dir (default state/<run>/<id>) before it is
acknowledged: a killed service restarted with the same directory loses nothing it acknowledged.
Settings: the ``reward_service:`` section of --config (see reward_service/config.py).
"""

from __future__ import annotations

import logging
import math
import queue
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

from pbrl import validate as V
from pbrl.bus import CACHE_MODELS, CACHE_SMALL, Bus, BusClosed
from pbrl.config import bus_config_from_args
from pbrl.process import EXIT_STOP_RUN, StopSignal, role_config, role_parser
from pbrl.reward_nets import RewardEnsemble
from pbrl.schema import (
    Label,
    LabelAck,
    MessageError,
    Metrics,
    PreferenceQuery,
    RewardModelSnapshot,
    RewardPredictReply,
    RewardPredictRequest,
    TrajectoryChunk,
    decode,
    encode,
    label_value,
    pack,
    unpack,
)
from pbrl.topics import check_name
from reward_service import acquisition
from reward_service.config import RewardServiceConfig
from reward_service.pool import PoolError, SegmentPool
from reward_service.queries import LabelBudget, QueryBook
from reward_service.store import JournalDamaged, StateError, StateStore
from reward_service.training import (
    FitResult,
    LabelSet,
    agreement,
    fit,
    preference_probs,
    segment_inputs,
    set_normaliser,
)

log = logging.getLogger("reward_service")

ROLE = "reward-service"
_WARM_SEGMENTS_PER_TICK = 32
_IDLE_MIN_S, _IDLE_MAX_S = 50e-6, 1e-3


def parse_parameters(text: str) -> dict[str, str]:
    """``labeler=a&lease_s=30`` (or zenoh's ``;`` separator) -> {"labeler": "a", "lease_s": "30"}."""
    out = {}
    for part in text.replace(";", "&").split("&"):
        key, _, value = part.partition("=")
        if key:
            out[key] = value
    return out


class RewardService:
    """One reward service: call :meth:`tick` in a loop (or :meth:`run`)."""

    def __init__(self, cfg: RewardServiceConfig, bus: Bus, store: StateStore):
        self.cfg = cfg
        self.bus = bus
        self.store = store
        self.rng = np.random.default_rng(cfg.seed)
        self.pool = SegmentPool(cfg.segment_length, cfg.pool_size, cfg.short_tail)
        self.book = QueryBook(store)
        self.budget = LabelBudget(cfg)
        self.labels = LabelSet(cfg.state_only, cfg.heldout_fraction)
        for q, y in self.book.labeled:
            self.labels.add(q, y)
        self.model: RewardEnsemble | None = None
        self.fitted_upto = 0      # trainable labels the current model (or the running fit) has seen
        saved = store.load_model()
        if saved is not None:
            try:
                self.model = RewardEnsemble.from_snapshot(decode(saved, RewardModelSnapshot, str(store.dir)))
                self.fitted_upto = self.model.num_labels
            except (ValueError, KeyError, TypeError) as exc:  # MessageError is a ValueError
                log.warning("%s/model.pb is not a usable model (%s): ignored; the model is refit from the "
                            "labels and its versions start again at 1", store.dir, exc)
        self.env_steps_base = store.load_env_steps()   # seen before this start (restart, resume)
        self.last_fit: FitResult | None = None
        self.env_agreement = float("nan")
        self._training: threading.Thread | None = None
        self._results: queue.Queue = queue.Queue()
        self._seq: dict[tuple[str, int], int] = {}
        self.counts = {"chunks_rejected": 0, "chunks_missed": 0, "predict_requests": 0,
                       "predict_errors": 0, "acquisitions": 0}
        t = bus.topics
        self.env_spec = V.EnvSpec.of(cfg.env) if cfg.env else None
        self._chunks = bus.subscribe(t.traj_all, TrajectoryChunk, capacity=256, ring=True,
                                     check=lambda chunk, key: V.check_chunk(chunk, key, self.env_spec))
        self._labels = bus.subscribe(t.labels_all, Label, capacity=1024, check=V.check_label)
        self._predict = bus.serve(t.reward_predict)
        self._latest = bus.serve(t.reward_latest)
        self._next = bus.serve(t.queries_next)
        self._model_pub = bus.publisher(t.reward_model, cache=CACHE_MODELS)
        self._issued_pub = bus.publisher(t.queries_issued, cache=CACHE_SMALL)
        self._metrics_pub = bus.publisher(t.metrics(bus.process_id))
        self._ack_pubs: dict = {}
        self._metrics_due = 0.0
        self._warm: tuple[int, int] | None = None   # (model version, pool.next_sid) fully scored
        log.info("state %s: %d queries pending, %d answers (%d trainable), model v%s",
                 store.dir, len(self.book.pending), self.book.answered, len(self.labels),
                 self.model.version if self.model else "-")

    # ------------------------------------------------------------------ the loop

    def run(self, stop: StopSignal) -> None:
        pause = _IDLE_MIN_S
        try:
            while not stop.is_set():
                if self.tick():
                    pause = _IDLE_MIN_S
                else:  # back off while idle: the machine is shared, a request resets the pause
                    time.sleep(pause)
                    pause = min(2 * pause, _IDLE_MAX_S)
        except BusClosed:
            pass

    def tick(self) -> bool:
        """Serve what is waiting, take new data, train and acquire when due; True if it did work."""
        busy = self._serve_predict()
        busy |= self._serve_small()
        busy |= self._take_labels()
        busy |= self._take_chunks()
        self.book.release_expired()
        busy |= self._collect_fit()
        self._maybe_train()
        self._maybe_acquire()
        if not busy:
            self._warm_cache()
        if time.monotonic() >= self._metrics_due:
            self.publish_metrics()
        return busy

    # ------------------------------------------------------------------ serving

    def _serve_predict(self) -> bool:
        served = False
        while (q := self._predict.get(timeout=0)) is not None:
            served = True
            self.counts["predict_requests"] += 1
            try:
                reply = self._predict_reply(q)
            except Exception as exc:  # an input no check foresaw: counted, answered, the service goes on
                self.bus.refusals.error(str(q.key_expr), exc)
                reply = RewardPredictReply(error=f"the request could not be served ({type(exc).__name__})")
            if reply.error:
                self.counts["predict_errors"] += 1
            self.bus.reply(q, reply)
            q.drop()
        return served

    def _predict_reply(self, q) -> RewardPredictReply:
        reply = RewardPredictReply()
        key = str(q.key_expr)
        if self.model is None:
            reply.error = (f"no reward model yet: the first version is trained once labels arrive "
                           f"({len(self.labels)} trainable labels so far); retry later or watch reward/model")
            return reply
        reply.model_version = self.model.version
        if q.payload is None:
            reply.error = "empty request: send a RewardPredictRequest with obs [B, ...] and action [B, ...]"
            return reply
        try:
            if len(q.payload) > self.bus.cfg.max_message_bytes:
                raise V.Refused(key, "too_big", f"request of {len(q.payload)} bytes is over max_message_bytes")
            req = decode(q.payload.to_bytes(), RewardPredictRequest, key)
            if not req.obs.dtype:
                raise ValueError(f"request has no obs: send obs [B, {self.model.obs_dim}]")
            obs, act = V.check_predict_request(req, key, self.cfg.max_predict_rows)
            members, mean, std = self.model.predict(obs, act)
        except MessageError as exc:
            self.bus.refusals.refuse(exc, key)
            reply.error = str(exc)
            return reply
        except ValueError as exc:
            reply.error = str(exc)
            return reply
        pack(members.numpy(), reply.member_reward)
        pack(mean.numpy(), reply.mean)
        pack(std.numpy(), reply.std)
        return reply

    def _serve_small(self) -> bool:
        busy = False
        while (q := self._latest.get(timeout=0)) is not None:
            busy = True
            if self.model is not None:
                self.bus.reply(q, self.model.to_snapshot())
            q.drop()
        while (q := self._next.get(timeout=0)) is not None:
            busy = True
            with self.bus.refusals.guard(str(q.key_expr)):
                self._hand_out(q)
            q.drop()
        return busy

    def _hand_out(self, q) -> None:
        params = parse_parameters(str(q.parameters))
        labeler = params.get("labeler", "")
        try:
            check_name("labeler", labeler)
            lease_s = float(params.get("lease_s") or self.cfg.lease_s)
            if not 0 < lease_s <= self.cfg.max_lease_s:
                raise ValueError(f"lease_s must be in (0, {self.cfg.max_lease_s}], not {lease_s}")
        except ValueError as exc:
            q.reply_err(f"queries/next needs parameters labeler=<id>&lease_s=<seconds>: {exc}".encode())
            return
        leased = self.book.lease(labeler, lease_s)
        if leased is not None:
            self.bus.reply(q, leased)

    # ------------------------------------------------------------------ labels

    def _take_labels(self) -> bool:
        got = self._labels.drain(256)
        for rec in got:
            with self.bus.refusals.guard(rec.key):
                self._take_label(rec)
        return bool(got)

    def _take_label(self, rec) -> None:
        label = rec.msg
        topic_id = rec.key.rsplit("/", 1)[-1]
        try:
            check_name("labeler id", topic_id)
        except ValueError as exc:
            raise V.Refused(rec.key, "labeler_id", str(exc)) from None
        if label.labeler_id and label.labeler_id != topic_id:
            reason = (f"labeler_id {label.labeler_id!r} does not match the topic labels/{topic_id}: "
                      "publish on labels/<your labeler_id>")
            self.book.refused += 1
        else:
            if not label.labeler_id:
                label.labeler_id = topic_id
            reason = self.book.answer(label, topic_id)
            if not reason and label_value(label.choice) is not None:
                self.labels.add(*self.book.labeled[-1])
        ack = LabelAck(query_id=label.query_id, labeler_id=topic_id, accepted=not reason,
                       reason=reason, labels_total=self.book.answered,
                       queue_length=self.book.queue_length, budget_total=self.cfg.budget_total)
        if topic_id not in self._ack_pubs:
            self._ack_pubs[topic_id] = self.bus.publisher(self.bus.topics.acks(topic_id), cache=CACHE_SMALL)
        self._ack_pubs[topic_id].put(ack)
        if reason:
            log.info("label from %s refused: %s", topic_id, reason)

    # ------------------------------------------------------------------ chunks

    def _take_chunks(self) -> bool:
        got = self._chunks.drain(64)
        for rec in got:
            with self.bus.refusals.guard(rec.key):
                self._take_chunk(rec)
        return bool(got)

    def _take_chunk(self, rec) -> None:
        h = rec.msg.header
        stream = (h.source_id, h.incarnation)
        last = self._seq.get(stream)
        if last is not None and h.seq > last + 1:
            self.counts["chunks_missed"] += h.seq - last - 1
        self._seq[stream] = h.seq
        try:
            self.pool.add_chunk(rec.msg, h.source_id, h.incarnation)
        except PoolError as exc:
            self.counts["chunks_rejected"] += 1
            log.warning("%s (%d chunks rejected)", exc, self.counts["chunks_rejected"])

    # ------------------------------------------------------------------ training

    def _template(self) -> RewardEnsemble:
        if self.model is not None:
            return self.model
        seg = self.book.labeled[0][0].left
        obs_dim = int(np.prod(unpack(seg.obs).shape[1:]))
        act_dim = int(np.prod(unpack(seg.action).shape[1:]))
        return RewardEnsemble(obs_dim, act_dim, self.cfg.ensemble_size, self.cfg.hidden_sizes,
                              self.cfg.state_only, generator=torch.Generator().manual_seed(self.cfg.seed))

    def _maybe_train(self) -> None:
        new = len(self.labels) - self.fitted_upto
        if self._training is not None or new <= 0:
            return
        every = self.cfg.train_every_labels or self.cfg.acquisition_size
        if self.book.pending and new < every:
            return
        template = self._template()
        data = self.labels.pair_data(self.cfg.max_labels)
        if self.model is None:  # the first fine-tune starts from a fresh net: give it input statistics
            template.set_input_normaliser(np.concatenate([data.left, data.right]).reshape(-1, template.input_dim))
        if len(self.pool):
            steps = self.pool.sample_steps(self.cfg.norm_samples, self.rng)
            recent = template.inputs(steps["obs"], steps["action"]).numpy()
            env_reward = steps["env_reward"].astype(np.float64)
        else:
            recent, env_reward = self.labels.steps()
        seed = int(self.rng.integers(2**62))
        self.fitted_upto = len(self.labels)
        self._training = threading.Thread(
            target=self._fit_job, args=(template, data, recent, env_reward, seed, self.fitted_upto),
            name="reward-fit", daemon=True)
        self._training.start()

    def _fit_job(self, template, data, recent, env_reward, seed, labels_seen) -> None:
        try:
            result = fit(template, data, self.cfg, np.random.default_rng(seed))
            inputs = torch.from_numpy(recent)
            set_normaliser(result.model, inputs)
            with torch.no_grad():
                predicted = result.model.raw(inputs).mean(0).numpy()
            self._results.put((result, agreement(predicted, env_reward), labels_seen))
        except Exception as exc:  # reported on the main thread, which decides what to do
            self._results.put(exc)

    def _collect_fit(self) -> bool:
        try:
            got = self._results.get_nowait()
        except queue.Empty:
            return False
        self._training = None
        if isinstance(got, Exception):
            raise got
        result, env_agreement, labels_seen = got
        net = result.model
        net.version = (self.model.version if self.model else 0) + 1
        net.num_labels = labels_seen
        snapshot = net.to_snapshot()
        self.store.save_model(encode(snapshot))
        self.model, self.last_fit, self.env_agreement = net, result, env_agreement
        self._model_pub.put(snapshot)
        log.info("model v%d: %d labels, %d epochs in %.2f s, held-out accuracy %.3f, env agreement %.3f",
                 net.version, labels_seen, result.epochs, result.seconds, result.heldout_accuracy, env_agreement)
        self.publish_metrics()
        return True

    # ------------------------------------------------------------------ acquisition

    def _score(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """Raw member returns [K, n] of segments obs [n, H, ...], act [n, H, ...]."""
        x = torch.from_numpy(segment_inputs(obs, act, self.model.state_only))
        with torch.no_grad():
            return self.model.segment_returns(x).numpy()

    def _warm_cache(self) -> None:
        """Score a few unscored pool segments, so an acquisition finds their returns cached."""
        if self.model is None or not len(self.pool) or self._warm == (self.model.version, self.pool.next_sid):
            return
        done = self.pool.member_returns(self.pool.recent_sids(), self._score, self.model.version,
                                        limit=_WARM_SEGMENTS_PER_TICK)
        if done is not None:
            self._warm = (self.model.version, self.pool.next_sid)

    def _maybe_acquire(self) -> None:
        cfg = self.cfg
        pending = len(self.book.pending)
        if len(self.pool) < 2 or pending >= cfg.queue_target:
            return
        if cfg.refit_between_acquisitions and (
            pending or self._training is not None or len(self.labels) > self.fitted_upto
        ):
            return
        room = self.budget.room(pending, self.book.answered, self.env_steps)
        n = int(min(cfg.acquisition_size, room, cfg.queue_target - pending))
        if n > 0:
            self.acquire(n)

    def acquire(self, n: int) -> list[PreferenceQuery]:
        """Choose ``n`` pairs from ``n * oversampling`` random candidates and issue them."""
        cfg = self.cfg
        name = cfg.acquisition
        if self.model is None and name not in acquisition.MODEL_FREE and name != "kcenter":
            name = "uniform"  # no model to score with yet
        episodes = cfg.near_on_policy_episodes if name == "near_on_policy" else 0
        left, right = self.pool.draw_pairs(n * cfg.oversampling, self.rng, episodes)
        count = len(left)
        if count == 0:  # near_on_policy: the last episodes hold fewer than two segments
            return []
        p = features = centers = None
        if name in acquisition.SCORES:
            returns = self.pool.member_returns(np.concatenate([left, right]), self._score, self.model.version)
            p = preference_probs(returns[:, :count] - returns[:, count:], cfg.error_model_rate)
        elif name == "kcenter":
            features, centers = self._kcenter_features(left, right)
        idx, scores = acquisition.select(name, n, self.rng, p=p, features=features, centers=centers, n=count)
        version = self.model.version if self.model else 0
        queries = []
        for qid, i, score in zip(self.book.next_ids(len(idx)), idx, scores):
            q = PreferenceQuery(query_id=qid, model_version=version, acquisition=name, score=float(score),
                                env_id=self.pool.env_id)
            q.left.CopyFrom(self.pool.segment(int(left[i])))
            q.right.CopyFrom(self.pool.segment(int(right[i])))
            queries.append(q)
        self.book.add(queries)
        for q in queries:
            self._issued_pub.put(q)
        self.counts["acquisitions"] += 1
        return queries

    def _kcenter_features(self, left, right) -> tuple[np.ndarray, np.ndarray | None]:
        """Candidate pair features [N, 2*H*D] and those of up to 2000 recent labelled pairs,
        standardised per dimension over both."""
        def flat(sids):
            x = segment_inputs(self.pool.arrays(sids, "obs"), self.pool.arrays(sids, "action"), self.cfg.state_only)
            return x.reshape(len(sids), -1)

        cand = np.concatenate([flat(left), flat(right)], axis=1)
        centers = None
        if len(self.labels):
            d = self.labels.pair_data(2000)
            centers = np.concatenate([d.left.reshape(len(d), -1), d.right.reshape(len(d), -1)], axis=1)
        both = cand if centers is None else np.concatenate([cand, centers])
        mu, sd = both.mean(0), both.std(0) + 1e-6
        return (cand - mu) / sd, None if centers is None else (centers - mu) / sd

    # ------------------------------------------------------------------ metrics

    @property
    def env_steps(self) -> int:
        return self.env_steps_base + self.pool.stats["env_steps"]

    def publish_metrics(self) -> None:
        self._metrics_due = time.monotonic() + self.cfg.metrics_interval_s
        self.store.save_env_steps(self.env_steps)
        book, fit_ = self.book, self.last_fit
        values = {
            "labels": book.answered,
            "labels_trainable": len(self.labels),
            "skipped": book.skipped,
            "refused": book.refused,
            "queue_length": book.queue_length,
            "leased": book.leased,
            "leases_expired": book.leases_expired,
            "queries_issued": book.issued,
            "budget_total": self.cfg.budget_total,
            "budget_left": self.budget.left(book.answered),
            "model_version": self.model.version if self.model else 0,
            "heldout_accuracy": self.model.heldout_accuracy if self.model else math.nan,
            "env_reward_agreement": self.env_agreement,
            "train_loss": fit_.train_loss if fit_ else math.nan,
            "train_accuracy": fit_.train_accuracy if fit_ else math.nan,
            "train_epochs": fit_.epochs if fit_ else 0,
            "train_seconds": fit_.seconds if fit_ else 0.0,
            "pool_segments": len(self.pool),
            **self.pool.stats,
            "env_steps": self.env_steps,
            **self.counts,
            **self.bus.refusals.as_metrics(),
        }
        self._metrics_pub.put(Metrics(role=ROLE, step=book.answered, values=values))


def main(argv: list[str] | None = None) -> int:
    parser = role_parser(ROLE, __doc__, default_id=ROLE)
    parser.add_argument("--state-dir", help="directory of the durable queries, labels and model "
                                            "(default state/<run>/<id>)")
    args = parser.parse_args(argv)
    cfg = role_config(args, "reward_service", RewardServiceConfig)
    torch.set_num_threads(cfg.torch_threads)
    state_dir = Path(args.state_dir) if args.state_dir else Path("state") / args.run / args.id
    try:
        store = StateStore(state_dir)
    except StateError as exc:
        print(f"pbrl {ROLE}: error: {exc}", file=sys.stderr)
        return EXIT_STOP_RUN if isinstance(exc, JournalDamaged) else 2
    stop = StopSignal()
    try:
        # announce only once every queryable is declared, so a peer that sees us can ask at once
        with Bus(bus_config_from_args(args), args.run, ROLE, args.id, announce=False) as bus:
            service = RewardService(cfg, bus, store)
            bus.announce()
            print(f"{ROLE} {args.id} ready: run {args.run}, state {state_dir}", flush=True)
            service.run(stop)
    finally:
        store.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
