"""The reward service's loop: one :class:`RewardService` serves predictions and query leases,
acknowledges labels, takes trajectory chunks into the pool, and hands out the fitting (to
:class:`~reward_service.training.BackgroundFit`) and the choice of queries (to
:func:`reward_service.acquisition.choose`). The command line is reward_service/main.py.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import torch

from pbrl import devices
from pbrl.bus import validate as V
from pbrl.bus.session import CACHE_MODELS, CACHE_SMALL, Bus, BusClosed
from pbrl.config import ConfigError
from pbrl.process import StopSignal
from pbrl.nets.reward import RewardEnsemble
from pbrl.bus.schema import (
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
    pack,
    unpack,
)
from pbrl.bus.topics import check_name
from reward_service import acquisition
from reward_service.config import RewardServiceConfig
from reward_service.pool import PoolError, SegmentPool
from reward_service.queries import LabelBudget, QueryBook
from reward_service.store import StateStore
from reward_service import fit_methods
from reward_service.fit_methods.rime import WarmStartData
from reward_service.fit_methods.surf import UnlabelledSegments
from reward_service.training import (
    BackgroundFit,
    FitResult,
    LabelSet,
    preference_probs,
    segment_inputs,
)

log = logging.getLogger("reward_service")

ROLE = "reward-service"
_WARM_SEGMENTS_PER_TICK = 32
_IDLE_MIN_S, _IDLE_MAX_S = 50e-6, 1e-3
_PREDICT_HOT_S = 0.05   # after a reward/predict, poll at the shortest pause this long: its asker
                        # (a relabelling loop, a benchmark) is likely to ask again at once


def parse_parameters(text: str) -> dict[str, str]:
    """``lease_s=30&x=1`` (or zenoh's ``;`` separator) -> {"lease_s": "30", "x": "1"}."""
    out = {}
    for part in text.replace(";", "&").split("&"):
        key, _, value = part.partition("=")
        if key:
            out[key] = value
    return out


def check_online(cfg: RewardServiceConfig) -> None:
    """Refuse what the online service does not run: the Preference Transformer is offline-only (the
    bus's reward/model and reward/predict carry per-step MLP ensembles, which the learner evaluates
    on single transitions)."""
    if cfg.model != "mlp":
        raise ConfigError(f"reward_service.model={cfg.model} is offline-only: the online reward service "
                          "trains and serves the MLP ensemble (model=mlp); refit a Preference Transformer "
                          "from a run's log with pbrl offline reward LOG --set model=transformer, or train "
                          "a policy on it with pbrl offline policy LOG --algo iql --reward-model transformer")


class RewardService:
    """One reward service: call :meth:`tick` in a loop (or :meth:`run`)."""

    def __init__(self, cfg: RewardServiceConfig, bus: Bus, store: StateStore):
        check_online(cfg)
        self.cfg = cfg
        self.bus = bus
        self.store = store
        self.device = devices.resolve(cfg.device, "reward_service.device")
        self.rng = np.random.default_rng(cfg.seed)
        self.pool = SegmentPool(cfg.segment_length, cfg.pool_size, cfg.short_tail)
        self.book = QueryBook(store, max_leases_per_labeler=cfg.max_leases_per_labeler)
        self.budget = LabelBudget(cfg)
        self.labels = LabelSet(cfg.state_only, cfg.heldout_fraction)
        for q, y in self.book.labeled:
            self.labels.add(q, y)
        self.model: RewardEnsemble | None = None
        self.fitted_upto = 0      # trainable labels the current model (or the running fit) has seen
        saved = store.load_model()
        if saved is not None:
            try:
                self.model = RewardEnsemble.from_snapshot(decode(saved, RewardModelSnapshot, str(store.dir)),
                                                          self.device)
                self.fitted_upto = self.model.num_labels
            except (ValueError, KeyError, TypeError) as exc:  # MessageError is a ValueError
                log.warning("%s/model.pb is not a usable model (%s): ignored; the model is refit from the "
                            "labels and its versions start again at 1", store.dir, exc)
        self.env_steps_base = store.load_env_steps()   # seen before this start (restart, resume)
        self.fitting = BackgroundFit(cfg)
        self.last_fit: FitResult | None = None
        self.env_agreement = float("nan")
        self._seq: dict[tuple[str, int], int] = {}
        self.counts = {"chunks_rejected": 0, "chunks_missed": 0, "predict_requests": 0,
                       "predict_errors": 0, "acquisitions": 0, "leases_capped": 0}
        t = bus.topics
        self.env_spec = V.EnvSpec.of(cfg.env) if cfg.env else None
        self._chunks = bus.subscribe(t.traj_all, TrajectoryChunk, capacity=256, ring=True,
                                     check=lambda chunk, key: V.check_chunk(chunk, key, self.env_spec))
        self._labels = bus.subscribe(t.labels_all, Label, capacity=1024, check=V.check_label)
        self._predict = bus.serve(t.reward_predict)
        self._latest = bus.serve(t.reward_latest)
        self._next = bus.serve(t.queries_next_all)
        self._model_pub = bus.publisher(t.reward_model, cache=CACHE_MODELS)
        self._issued_pub = bus.publisher(t.queries_issued, cache=CACHE_SMALL)
        self._metrics_pub = bus.publisher(t.metrics(bus.process_id))
        self._ack_pubs: dict = {}
        self._metrics_due = 0.0
        self._predict_hot_until = 0.0
        self._warm: tuple[int, int] | None = None   # (model version, pool.next_sid) fully scored
        self.repeated = acquisition.RepeatedPair(cfg.repeat_pair) if cfg.repeat_pair else None
        log.info("state %s: %d queries pending, %d answers (%d trainable), model v%s, on %s",
                 store.dir, len(self.book.pending), self.book.answered, len(self.labels),
                 self.model.version if self.model else "-", self.device)

    # ------------------------------------------------------------------ the loop

    def run(self, stop: StopSignal) -> None:
        pause = _IDLE_MIN_S
        try:
            while not stop.is_set():
                if self.tick():
                    pause = _IDLE_MIN_S
                else:  # back off while idle: the machine is shared, a request resets the pause
                    time.sleep(pause)
                    if time.monotonic() >= self._predict_hot_until:
                        pause = min(2 * pause, _IDLE_MAX_S)
        except BusClosed:
            pass

    def tick(self) -> bool:
        """Serve what is waiting, take new data, train and acquire when due; True if it did work."""
        busy = self._serve_predict()
        busy |= self._serve_latest_model()
        busy |= self._serve_query_leases()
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
        if served:
            self._predict_hot_until = time.monotonic() + _PREDICT_HOT_S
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
            members, mean, std = self.model.predict(obs, act)   # numpy in: CPU tensors out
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

    def _serve_latest_model(self) -> bool:
        served = False
        while (q := self._latest.get(timeout=0)) is not None:
            served = True
            if self.model is not None:
                self.bus.reply(q, self.model.to_snapshot())
            q.drop()
        return served

    def _serve_query_leases(self) -> bool:
        served = False
        while (q := self._next.get(timeout=0)) is not None:
            served = True
            with self.bus.refusals.guard(str(q.key_expr)):
                self._hand_out(q)
            q.drop()
        return served

    def _hand_out(self, q) -> None:
        """``queries/next/<labeler id>?lease_s=S``: the oldest free query, leased to the key's
        labeler for S seconds (at most max_lease_s: the reply's lease_expires_ns says when it
        ends), or nothing (none free, or the labeler holds max_leases_per_labeler already)."""
        try:
            labeler = self.bus.topics.queries_next_labeler(str(q.key_expr))
            if len(labeler) > V.MAX_ID_CHARS:
                raise ValueError(f"a labeler id has at most {V.MAX_ID_CHARS} characters, not {len(labeler)}")
            params = parse_parameters(str(q.parameters))
            named = params.get("labeler")
            if named is not None and named != labeler:
                raise ValueError(f"labeler={named[:64]!r} does not match the key's labeler id {labeler!r}: "
                                 f"ask on queries/next/<your labeler id> (the labeler parameter is not needed)")
            lease_s = float(params.get("lease_s") or self.cfg.lease_s)
            if not (math.isfinite(lease_s) and lease_s > 0):
                raise ValueError(f"lease_s must be a number of seconds > 0 (at most max_lease_s="
                                 f"{self.cfg.max_lease_s:g} are granted), not {lease_s}")
        except ValueError as exc:
            q.reply_err(f"queries/next/<labeler id>?lease_s=<seconds>: {str(exc)[:300]}".encode())
            return
        capped = lease_s > self.cfg.max_lease_s
        leased = self.book.lease(labeler, min(lease_s, self.cfg.max_lease_s))
        if leased is not None:
            self.counts["leases_capped"] += capped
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
        answer = self.book.answer(label, topic_id, label.header.source_id)
        if answer.reason:
            self.bus.refusals.count(rec.key, answer.reason, f"label refused: {answer.refusal}")
        if answer.trainable is not None:
            self.labels.add(*answer.trainable)
        reason = answer.refusal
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
        if self.fitting.running or new <= 0:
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
        given = {"surf": self._unlabelled_segments(),
                 "rime_warm_start": self._warm_start_data(template) if self.model is None else None}
        seed = int(self.rng.integers(2**62))
        self.fitted_upto = len(self.labels)
        self.fitting.start(template, data, recent, env_reward, seed, self.fitted_upto, given)

    def _unlabelled_segments(self) -> UnlabelledSegments | None:
        """SURF's unlabelled segments: up to ``surf_segments`` pool segments as net inputs [U, H, D]
        and their env returns [U] (the pseudo-labels' audit); None with SURF off."""
        cfg = self.cfg
        if not (cfg.surf and cfg.surf_ratio) or len(self.pool) < 2:
            return None
        sids = self.pool.sample_sids(cfg.surf_segments, self.rng)
        inputs = segment_inputs(self.pool.arrays(sids, "obs"), self.pool.arrays(sids, "action"), cfg.state_only)
        return UnlabelledSegments(inputs, self.pool.arrays(sids, "env_reward").astype(np.float64).sum(1))

    def _warm_start_data(self, template: RewardEnsemble) -> WarmStartData | None:
        """RIME's warm start before the first fit: ``norm_samples`` pooled steps (inputs and states)
        and as many other pooled states as k-NN references; None when off or the pool is empty."""
        n = self.cfg.norm_samples
        if not self.cfg.rime_warm_start_steps or not len(self.pool):
            return None
        steps, refs = self.pool.sample_steps(n, self.rng), self.pool.sample_steps(n, self.rng)
        return WarmStartData(template.inputs(steps["obs"], steps["action"]).numpy(),
                             steps["obs"].reshape(n, -1), refs["obs"].reshape(n, -1))

    def _collect_fit(self) -> bool:
        refit = self.fitting.collect()
        if refit is None:
            return False
        result = refit.fit
        net = result.model
        net.version = (self.model.version if self.model else 0) + 1
        net.num_labels = refit.labels_seen
        snapshot = net.to_snapshot()
        self.store.save_model(encode(snapshot))
        self.model, self.last_fit, self.env_agreement = net, result, refit.env_agreement
        self._model_pub.put(snapshot)
        log.info("model v%d: %d labels, %d epochs in %.2f s, held-out accuracy %.3f, env agreement %.3f",
                 net.version, refit.labels_seen, result.epochs, result.seconds, result.heldout_accuracy,
                 refit.env_agreement)
        if (warmed := result.method_metrics.get("rime_warm_start")) is not None:
            log.info("RIME warm start: %d steps, correlation with the state-entropy reward %.3f",
                     warmed.steps, warmed.correlation)
        self.publish_metrics()
        return True

    # ------------------------------------------------------------------ acquisition

    def _score(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """Raw member returns [K, n] of segments obs [n, H, ...], act [n, H, ...]."""
        x = self.model.inputs(obs, act, lead=2).to(self.device)
        with torch.no_grad():
            return self.model.segment_returns(x).cpu().numpy()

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
            pending or self.fitting.running or len(self.labels) > self.fitted_upto
        ):
            return
        room = self.budget.room(pending, self.book.answered, self.env_steps)
        n = int(min(cfg.acquisition_size, room, cfg.queue_target - pending))
        if n > 0:
            self.acquire(n)

    def acquire(self, n: int) -> list[PreferenceQuery]:
        """Choose ``n`` pairs from ``n * oversampling`` random candidates and issue them."""
        cfg = self.cfg
        chosen = acquisition.choose(
            cfg.acquisition, n, self.pool, self.rng, oversampling=cfg.oversampling,
            recent_episodes=cfg.near_on_policy_episodes,
            pair_probs=self._pair_probs if self.model is not None else None,
            segment_features=self._segment_features, labelled_pairs=self._labelled_pair_features,
            repeated=self.repeated)
        if chosen is None:
            return []
        version = self.model.version if self.model else 0
        queries = []
        ids = self.book.next_ids(len(chosen.left))
        for qid, left, right, score in zip(ids, chosen.left, chosen.right, chosen.scores):
            q = PreferenceQuery(query_id=qid, model_version=version, acquisition=chosen.name, score=float(score),
                                env_id=self.pool.env_id)
            q.left.CopyFrom(self.pool.segment(int(left)))
            q.right.CopyFrom(self.pool.segment(int(right)))
            queries.append(q)
        self.book.add(queries)
        for q in queries:
            self._issued_pub.put(q)
        self.counts["acquisitions"] += 1
        if self.repeated is not None:
            self.repeated.count(chosen.left, chosen.right)
        return queries

    def _pair_probs(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Per-member P[left ≻ right] [K, N] of pool segment pairs, from their cached returns."""
        returns = self.pool.member_returns(np.concatenate([left, right]), self._score, self.model.version)
        return preference_probs(returns[:, :len(left)] - returns[:, len(left):], self.cfg.error_model_rate)

    def _segment_features(self, sids: np.ndarray) -> np.ndarray:
        """Pool segments as flat net inputs [n, H*D]."""
        x = segment_inputs(self.pool.arrays(sids, "obs"), self.pool.arrays(sids, "action"), self.cfg.state_only)
        return x.reshape(len(sids), -1)

    def _labelled_pair_features(self, limit: int) -> np.ndarray | None:
        """The most recent ``limit`` labelled pairs as flat net inputs [C, 2*H*D]; None without labels."""
        if not len(self.labels):
            return None
        d = self.labels.pair_data(limit)
        return np.concatenate([d.left.reshape(len(d), -1), d.right.reshape(len(d), -1)], axis=1)

    # ------------------------------------------------------------------ metrics

    @property
    def env_steps(self) -> int:
        return self.env_steps_base + self.pool.stats["env_steps"]

    def publish_metrics(self) -> None:
        self._metrics_due = time.monotonic() + self.cfg.metrics_interval_s
        self.store.save_env_steps(self.env_steps)
        self._metrics_pub.put(Metrics(role=ROLE, step=self.book.answered, values=self.metric_values()))

    def metric_values(self) -> dict[str, float]:
        """What :meth:`publish_metrics` sends."""
        book, fit_ = self.book, self.last_fit
        return {
            "labels": book.answered,
            "labels_trainable": len(self.labels),
            "skipped": book.skipped,
            "refused": book.refused,
            "queue_length": book.queue_length,
            "leased": book.leased,
            "leases_expired": book.leases_expired,
            "leases_withheld": book.leases_withheld,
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
            "train_best_epoch": fit_.best_epoch if fit_ else 0,
            "early_stopping_labels": fit_.early_stopping_labels if fit_ else 0,
            **fit_methods.published(fit_),
            "pool_segments": len(self.pool),
            **self.pool.stats,
            "env_steps": self.env_steps,
            **self.counts,
            **(self.repeated.metrics() if self.repeated is not None else {}),
            **self.bus.refusals.as_metrics(),
        }
