"""Leases, answers, the budget and the durable journal, without the bus."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from pbrl.bus import schema as S
from pbrl.config import ConfigError
from reward_service.config import RewardServiceConfig
from reward_service.queries import Answer, LabelBudget, QueryBook
from reward_service.store import StateError, StateStore


class Clock:
    def __init__(self):
        self.ns = 1_000_000_000_000

    def __call__(self):
        return self.ns

    def advance(self, seconds):
        self.ns += int(seconds * 1e9)


def queries(book, n):
    out = []
    for qid in book.next_ids(n):
        q = S.PreferenceQuery(query_id=qid, env_id="Toy-v0", acquisition="uniform")
        for seg in (q.left, q.right):
            S.pack(np.ones((5, 2), np.float32), seg.obs)
            S.pack(np.zeros((5, 1), np.float32), seg.action)
            S.pack(np.arange(5, dtype=np.float32), seg.env_reward)
        out.append(q)
    return out


def label(qid, labeler, choice=S.Choice.LEFT):
    return S.Label(query_id=qid, labeler_id=labeler, choice=choice, teacher="oracle")


def test_a_query_is_leased_to_one_labeler_and_returns_after_the_lease(tmp_path):
    clock = Clock()
    book = QueryBook(StateStore(tmp_path), clock)
    book.add(queries(book, 2))
    a = book.lease("lab-a", 10)
    b = book.lease("lab-b", 10)
    assert (a.query_id, b.query_id) == ("q0000000", "q0000001")
    assert a.lease_expires_ns == clock.ns + 10 * 10**9 and a.left.obs.shape == [5, 2]
    assert book.lease("lab-c", 10) is None and book.queue_length == 0
    clock.advance(11)
    assert book.queue_length == 2
    again = book.lease("lab-c", 10)
    assert again.query_id == "q0000000"
    assert "leased to lab-c" in book.answer(label("q0000000", "lab-a"), "lab-a").refusal
    assert "expired" in book.answer(label("q0000001", "lab-b"), "lab-b").refusal
    accepted = book.answer(label("q0000000", "lab-c"), "lab-c")
    query, value = accepted.trainable
    assert accepted.refusal == "" and query.query_id == "q0000000" and value == 1.0
    assert book.answered == 1 and len(book.labeled) == 1 and book.labeled[0][1] == 1.0


def test_labels_are_accepted_once_skips_decline_and_unknown_ids_are_refused(tmp_path):
    book = QueryBook(StateStore(tmp_path), Clock())
    book.add(queries(book, 3))
    for _ in range(3):
        book.lease("lab", 30)
    assert book.answer(label("q0000000", "lab", S.Choice.EQUAL), "lab").refusal == ""
    assert book.labeled[-1][1] == 0.5
    duplicate = book.answer(label("q0000000", "lab"), "lab").refusal
    assert duplicate.startswith("duplicate: query q0000000 was already answered")
    assert "unknown query id 'q9'" in book.answer(label("q9", "lab"), "lab").refusal
    assert "not an answer" in book.answer(label("q0000001", "lab", S.Choice.CHOICE_UNSPECIFIED), "lab").refusal
    assert "leased to lab, not other" in book.answer(label("q0000002", "other"), "other").refusal
    assert book.answer(label("q0000001", "lab", S.Choice.SKIP), "lab") == Answer()  # accepted, not trainable
    assert (book.answered, book.skipped, len(book.labeled), book.refused) == (2, 1, 1, 4)
    assert "q0000001" not in book.pending


def test_a_label_names_the_labeler_of_its_topic(tmp_path):
    book = QueryBook(StateStore(tmp_path), Clock())
    book.add(queries(book, 2))
    book.lease("lab", 30)
    book.lease("lab", 30)
    assert "does not match the topic labels/lab" in book.answer(label("q0000000", "other"), "lab").refusal
    assert book.refused == 1 and "q0000000" in book.pending
    unnamed = label("q0000000", "")
    assert book.answer(unnamed, "lab").trainable is not None
    assert unnamed.labeler_id == "lab" and book.closed["q0000000"] == "LEFT by lab"


def test_the_journal_brings_back_labels_pending_queries_and_leases(tmp_path):
    clock = Clock()
    book = QueryBook(StateStore(tmp_path), clock)
    book.add(queries(book, 3))
    book.lease("lab", 30)
    book.lease("lab", 30)
    assert book.answer(label("q0000000", "lab"), "lab").refusal == ""
    book.store.close()
    with open(tmp_path / "journal", "ab") as f:
        f.write(b"\x40\x00\x00\x00\x01garbage")  # a record torn by a kill mid-write

    again = QueryBook(StateStore(tmp_path), clock)
    assert again.store.torn_bytes == 12
    assert list(again.pending) == ["q0000001", "q0000002"] and again.answered == 1
    assert again.labeled[0][0].query_id == "q0000000" and again.labeled[0][0].left.obs.shape == [5, 2]
    assert again.leases["q0000001"].labeler == "lab"
    assert again.answer(label("q0000000", "lab"), "lab").refusal.startswith("duplicate")
    assert again.next_ids(1) == ["q0000003"]
    with pytest.raises(StateError, match="in use by another reward service"):
        StateStore(tmp_path)


def test_budget_total_rounds_and_schedule():
    b = LabelBudget(RewardServiceConfig(budget_total=25))
    assert b.room(issued_open=5, answered=18, env_steps=0) == 2 and b.left(18) == 7
    rounds = LabelBudget(RewardServiceConfig(budget_per_round=10, round_every_steps=1000))
    assert rounds.room(0, 10, 999) == 0 and rounds.room(0, 10, 1000) == 10
    back_to_back = LabelBudget(RewardServiceConfig(budget_per_round=10))
    assert back_to_back.room(4, 6, 0) == 0 and back_to_back.room(0, 10, 0) == 10
    sched = LabelBudget(RewardServiceConfig(budget_schedule=[[0, 10], [1000, 110]]))
    assert sched.room(0, 0, 0) == 10 and sched.room(0, 10, 500) == 50 and sched.room(0, 0, 10**6) == 110
    assert LabelBudget(RewardServiceConfig()).room(100, 10**6, 0) == float("inf")


def test_the_first_round_waits_for_first_round_steps():
    # only a per-round budget with rounds every 1000 steps from step 5000: rounds begin at 5000,
    # 6000, 7000, ...
    rounds = LabelBudget(RewardServiceConfig(budget_per_round=10, round_every_steps=1000,
                                             first_round_steps=5000))
    assert [rounds.ceiling(0, s) for s in (0, 999, 1000, 4999)] == [0, 0, 0, 0]
    assert [rounds.ceiling(0, s) for s in (5000, 5999, 6000, 7500, 9000)] == [10, 10, 20, 30, 50]
    assert rounds.room(issued_open=3, answered=0, env_steps=4999) == 0
    assert rounds.room(3, 0, 5000) == 7 and rounds.room(0, 20, 6999) == 0 and rounds.room(0, 20, 7000) == 10

    # rounds back to back (the next once one is answered), none before step 5000
    back_to_back = LabelBudget(RewardServiceConfig(budget_per_round=10, first_round_steps=5000))
    assert back_to_back.ceiling(0, 4999) == 0 and back_to_back.ceiling(0, 5000) == 10
    assert back_to_back.ceiling(10, 5000) == 20 and back_to_back.ceiling(25, 10**6) == 30

    # no per-round limit: the whole total opens at step 5000
    total = LabelBudget(RewardServiceConfig(budget_total=100, first_round_steps=5000))
    assert total.ceiling(0, 4999) == 0 and total.ceiling(0, 5000) == 100 and total.left(0) == 100
    assert LabelBudget(RewardServiceConfig(first_round_steps=5000)).ceiling(0, 4999) == 0
    assert LabelBudget(RewardServiceConfig(first_round_steps=5000)).ceiling(0, 5000) == float("inf")

    # the schedule keeps its absolute env steps: 0 before 5000, then its own ceiling
    sched = LabelBudget(RewardServiceConfig(budget_schedule=[[0, 10], [10000, 110]], first_round_steps=5000))
    assert sched.ceiling(0, 4000) == 0 and sched.ceiling(0, 5000) == 60 and sched.ceiling(0, 20000) == 110
    both = LabelBudget(RewardServiceConfig(budget_schedule=[[0, 10], [10000, 110]], budget_per_round=25,
                                           round_every_steps=2000, budget_total=70, first_round_steps=5000))
    # at 5000: min(total 70, 1 round * 25, schedule 60); 7000: min(70, 50, 80); 9000: min(70, 75, 100)
    assert [both.ceiling(0, s) for s in (4999, 5000, 7000, 9000)] == [0, 25, 50, 70]

    # first_round_steps=0 keeps the old rounds: round 1 at step 0
    plain = LabelBudget(RewardServiceConfig(budget_per_round=10, round_every_steps=1000))
    assert [plain.ceiling(0, s) for s in (0, 999, 1000, 2500)] == [10, 10, 20, 30]


# each schedule's rate, as its source states it: imitation's query schedules over the fraction x
# of training, Christiano et al.'s labeling rate c / (T + c) over env steps T
RATES = {
    "hyperbolic": lambda T, P, c: 1.0 / (1.0 + T / P),
    "inverse_quadratic": lambda T, P, c: 1.0 / (1.0 + (T / P) ** 2),
    "christiano": lambda T, P, c: c / (T + c),
}


def given_by(schedule: str, T: float, P: float, c: float) -> float:
    """The share of a schedule's labels given by T env steps of its period P: the rate integrated
    numerically (midpoint rule) over [0, T], over its integral over [0, P]."""
    def integral(upto):
        steps = 200_000
        t = (np.arange(steps) + 0.5) * (upto / steps)
        return float(RATES[schedule](t, P, c).sum() * (upto / steps))
    return integral(min(T, P)) / integral(P)


def test_label_schedules_give_the_budget_at_their_rates():
    B, first, total_steps = 200, 4000, 24000        # the period: env steps 4000..24000
    P = total_steps - first
    for schedule, c in (("hyperbolic", 5e6), ("inverse_quadratic", 5e6), ("christiano", 5e6),
                        ("christiano", 3000)):
        for fraction in (0.0, 0.25):
            cfg = RewardServiceConfig(label_schedule=schedule, budget_total=B, schedule_steps=total_steps,
                                      first_round_steps=first, initial_label_fraction=fraction,
                                      christiano_scale_steps=int(c), budget_per_round=7)  # not used
            budget = LabelBudget(cfg)
            B0 = int(fraction * B)
            assert [budget.ceiling(0, t) for t in (0, 1000, first - 1)] == [0, 0, 0]
            assert budget.ceiling(0, first) == B0                 # the initial labels, at once
            for t in (first + 1, first + 700, first + 3000, first + 9999, first + 15000, total_steps - 1):
                want = B0 + (B - B0) * given_by(schedule, t - first, P, c)
                got = budget.ceiling(0, t)
                assert got == int(got) and want - 1 < got <= want + 1e-6, (schedule, c, fraction, t, got, want)
            assert budget.ceiling(0, total_steps) == B and budget.ceiling(0, 10**9) == B
            # what is answered or waiting comes off the room, as with rounds
            t = first + 5000
            assert budget.room(issued_open=3, answered=10, env_steps=t) == budget.ceiling(0, t) - 13

            # in rounds of 2000 env steps from first_round_steps, round r gets its share of the
            # period at its start: the labels given by the end of round r
            rounds = LabelBudget(dataclasses.replace(cfg, round_every_steps=2000))
            assert rounds.ceiling(0, first - 1) == 0
            for t in (first, first + 1999, first + 2000, first + 7500, first + 18000, total_steps - 1):
                r = (t - first) // 2000 + 1
                want = B0 + (B - B0) * given_by(schedule, r * 2000, P, c)
                got = rounds.ceiling(0, t)
                assert want - 1 < got <= want + 1e-6, (schedule, c, fraction, t, got, want)
            assert rounds.ceiling(0, first + 18000) == B              # round 10 ends at the period's end

    # the shapes: each gives more early than a constant rate would; inverse-quadratic's rate starts
    # flat (less than hyperbolic's first quarter, more by the third), a small Christiano scale most
    ceilings = {s: [LabelBudget(RewardServiceConfig(label_schedule=s, budget_total=B, schedule_steps=total_steps,
                                                    first_round_steps=first, christiano_scale_steps=3000)
                                ).ceiling(0, first + P * k // 4) for k in (1, 2, 3)] for s in RATES}
    assert all(c > B * k / 4 for got in ceilings.values() for k, c in zip((1, 2, 3), got)), ceilings
    assert ceilings["inverse_quadratic"][0] < ceilings["hyperbolic"][0]
    assert ceilings["inverse_quadratic"][2] > ceilings["hyperbolic"][2]
    assert all(ceilings["christiano"][i] > max(ceilings["hyperbolic"][i], ceilings["inverse_quadratic"][i])
               for i in range(3))
    # the total and budget_schedule still cap a schedule
    capped = LabelBudget(RewardServiceConfig(label_schedule="hyperbolic", budget_total=B, schedule_steps=10000,
                                             budget_schedule=[[0, 0], [10000, 50]]))
    assert capped.ceiling(0, 5000) == 25 and capped.ceiling(0, 10000) == 50


def test_rounds_give_the_initial_fraction_at_the_start_then_their_rounds():
    cfg = dict(budget_total=100, budget_per_round=10, first_round_steps=5000, initial_label_fraction=0.3)
    rounds = LabelBudget(RewardServiceConfig(**cfg, round_every_steps=1000))
    assert [rounds.ceiling(0, t) for t in (4999, 5000, 6000, 9000, 20000)] == [0, 40, 50, 80, 100]
    back_to_back = LabelBudget(RewardServiceConfig(**cfg))
    assert [back_to_back.ceiling(n, 5000) for n in (0, 35, 40, 95)] == [40, 40, 50, 100]
    # the default is today's rounds: nothing at the start but the first round
    assert LabelBudget(RewardServiceConfig(budget_total=100, budget_per_round=10, round_every_steps=1000)
                       ).ceiling(0, 0) == 10


def test_a_label_schedule_needs_the_runs_steps_and_a_total():
    with pytest.raises(ConfigError, match="label_schedule 'linear' is not one of rounds, hyperbolic"):
        RewardServiceConfig(label_schedule="linear")
    with pytest.raises(ConfigError, match=r"label_schedule=hyperbolic needs schedule_steps, the run's total "
                                          r"env steps \(pbrl local sets it from --steps\)"):
        RewardServiceConfig(label_schedule="hyperbolic", budget_total=100)
    with pytest.raises(ConfigError, match="above first_round_steps=5000; it is 5000"):
        RewardServiceConfig(label_schedule="christiano", budget_total=100, schedule_steps=5000,
                            first_round_steps=5000)
    with pytest.raises(ConfigError, match="label_schedule=inverse_quadratic spreads budget_total"):
        RewardServiceConfig(label_schedule="inverse_quadratic", schedule_steps=10000)
    with pytest.raises(ConfigError, match="initial_label_fraction must be in"):
        RewardServiceConfig(budget_total=100, initial_label_fraction=1.5)
    with pytest.raises(ConfigError, match="initial_label_fraction=0.1 is a fraction of budget_total"):
        RewardServiceConfig(initial_label_fraction=0.1)
    with pytest.raises(ConfigError, match="christiano_scale_steps must be at least 1"):
        RewardServiceConfig(christiano_scale_steps=0)
    # rounds need no steps (schedule_steps is not used by them)
    assert RewardServiceConfig(budget_total=100, schedule_steps=0).label_schedule == "rounds"


def test_bad_settings_are_refused_by_name():
    with pytest.raises(ConfigError, match="first_round_steps must be >= 0"):
        RewardServiceConfig(first_round_steps=-1)
    with pytest.raises(ConfigError, match="acquisition 'random' is not one of uniform"):
        RewardServiceConfig(acquisition="random")
    with pytest.raises(ConfigError, match="budget_schedule"):
        RewardServiceConfig(budget_schedule=[[100, 5], [50, 10]])
    with pytest.raises(ConfigError, match="lease_s"):
        RewardServiceConfig(lease_s=0)


# ---------------------------------------------------------------------- who may hold and answer a query


def test_a_label_published_by_another_process_is_refused_with_the_reason(tmp_path):
    book = QueryBook(StateStore(tmp_path), Clock())
    book.add(queries(book, 3))
    for labeler in ("lab-h.alice", "lab-h.alice", "lab"):
        book.lease(labeler, 30)
    # labels/lab-h.alice published by process lab-h2 (its header's source): not lab-h's annotator
    refused = book.answer(label("q0000000", "lab-h.alice"), "lab-h.alice", source="lab-h2")
    assert refused.reason == "source" and refused.trainable is None
    assert refused.refusal.startswith("source: labels/lab-h.alice was published by process 'lab-h2'")
    assert book.refused == 1 and "q0000000" in book.pending and not book.closed
    # "lab" is no prefix of "lab-h.alice" (ids are P or P.<name>), nor the empty source anyone's
    assert book.answer(label("q0000000", "lab-h.alice"), "lab-h.alice", source="lab").reason == "source"
    assert book.answer(label("q0000002", "lab"), "lab", source="").reason == "source"
    # from the lease holder's own process: accepted, as P.<name> and as P
    assert book.answer(label("q0000000", "lab-h.alice"), "lab-h.alice", source="lab-h") == Answer(
        trainable=book.labeled[-1])
    assert book.answer(label("q0000001", "lab-h.alice"), "lab-h.alice", source="lab-h").refusal == ""
    assert book.answer(label("q0000002", "lab"), "lab", source="lab").refusal == ""
    assert (book.answered, book.refused) == (3, 3)


def test_one_labeler_holds_at_most_max_leases_per_labeler(tmp_path):
    clock = Clock()
    book = QueryBook(StateStore(tmp_path), clock, max_leases_per_labeler=2)
    book.add(queries(book, 5))
    assert [book.lease("greedy", 30).query_id for _ in range(2)] == ["q0000000", "q0000001"]
    assert book.lease("greedy", 30) is None and book.leases_withheld == 1
    assert book.held_by("greedy") == 2 and book.queue_length == 3
    # its annotators and other labelers still get the rest
    assert book.lease("greedy.alice", 30).query_id == "q0000002"
    assert book.lease("other", 30).query_id == "q0000003"
    # an answered or expired lease frees a place
    assert book.answer(label("q0000000", "greedy"), "greedy").refusal == ""
    assert book.lease("greedy", 30).query_id == "q0000004"
    assert book.lease("greedy", 30) is None and book.leases_withheld == 1   # none free: not withheld
    clock.advance(31)
    assert book.held_by("greedy") == 0
    assert [book.lease("greedy", 30).query_id for _ in range(2)] == ["q0000001", "q0000002"]
    assert book.lease("greedy", 30) is None and book.leases_withheld == 2
    # without a cap one labeler may lease every query
    unlimited = QueryBook(StateStore(tmp_path / "b"), clock)
    unlimited.add(queries(unlimited, 20))
    assert all(unlimited.lease("lab", 30) for _ in range(20)) and unlimited.lease("lab", 30) is None
    assert unlimited.leases_withheld == 0


def test_lease_settings_are_checked():
    cfg = RewardServiceConfig()
    assert (cfg.max_lease_s, cfg.max_leases_per_labeler) == (900.0, 16)
    from labeler.config import LabelerConfig

    assert LabelerConfig().human_lease_s <= cfg.max_lease_s and LabelerConfig().lease_s <= cfg.max_lease_s
    with pytest.raises(ConfigError, match=r"lease_s must be in \(0, max_lease_s=900.0\], not 1000"):
        RewardServiceConfig(lease_s=1000)
    with pytest.raises(ConfigError, match="max_lease_s must be a number of seconds > 0, not inf"):
        RewardServiceConfig(max_lease_s=float("inf"))
    with pytest.raises(ConfigError, match="max_leases_per_labeler must be a whole number >= 0"):
        RewardServiceConfig(max_leases_per_labeler=-1)
    assert RewardServiceConfig(max_leases_per_labeler=0).max_leases_per_labeler == 0


# ---------------------------------------------------------------------- the service's side, with a stand-in bus


class FakeInbox:
    def __init__(self):
        self.items = []

    def get(self, timeout=None):
        return self.items.pop(0) if self.items else None

    def drain(self, limit):
        out, self.items = self.items[:limit], self.items[limit:]
        return out


class FakeQuery:
    def __init__(self, key, parameters=""):
        self.key_expr, self.parameters = key, parameters
        self.replies, self.errors = [], []

    def reply_err(self, payload: bytes):
        self.errors.append(payload.decode())

    def drop(self):
        pass


class FakeBus:
    """What RewardService uses of a Bus, without zenoh: inboxes to fill, puts and replies kept."""

    def __init__(self):
        from pbrl.config import BusConfig
        from pbrl.bus.topics import Topics
        from pbrl.bus.validate import Refusals

        self.topics, self.process_id, self.cfg = Topics("run-1"), "reward-service", BusConfig()
        self.refusals = Refusals()
        self.inboxes: dict[str, FakeInbox] = {}
        self.sent: list[tuple[str, object]] = []

    def subscribe(self, key, cls=None, **_):
        return self.inboxes.setdefault(key, FakeInbox())

    serve = subscribe

    def publisher(self, key, **_):
        bus = self

        class Pub:
            def put(self, msg):
                bus.sent.append((key, msg))
        return Pub()

    def reply(self, query, msg):
        query.replies.append(msg)


@pytest.fixture
def service(tmp_path):
    from reward_service.service import RewardService

    bus = FakeBus()
    svc = RewardService(RewardServiceConfig(device="cpu", max_lease_s=100, max_leases_per_labeler=2), bus,
                        StateStore(tmp_path))
    svc.book.add(queries(svc.book, 4))
    yield svc, bus
    svc.store.close()


def pull(svc, bus, key_labeler, parameters="lease_s=30"):
    q = FakeQuery(bus.topics.queries_next(key_labeler), parameters)
    bus.inboxes[bus.topics.queries_next_all].items.append(q)
    svc._serve_query_leases()
    return q


def test_the_lease_goes_to_the_labeler_the_key_names(service):
    svc, bus = service
    assert bus.topics.queries_next("lab.alice") == "pbrl/run-1/queries/next/lab.alice"
    assert bus.topics.queries_next_all == "pbrl/run-1/queries/next/*"
    got = pull(svc, bus, "lab.alice")
    assert [r.query_id for r in got.replies] == ["q0000000"] and not got.errors
    assert svc.book.leases["q0000000"].labeler == "lab.alice"
    same = pull(svc, bus, "lab", "labeler=lab&lease_s=30")       # the old parameter, if it agrees
    assert [r.query_id for r in same.replies] == ["q0000001"]
    other = pull(svc, bus, "lab", "labeler=lab.bob&lease_s=30")
    assert not other.replies and "labeler='lab.bob' does not match the key's labeler id 'lab'" in other.errors[0]
    for key in ("*", "x" * 200):
        bad = FakeQuery(bus.topics.key(f"queries/next/{key}"), "lease_s=1")
        bus.inboxes[bus.topics.queries_next_all].items.append(bad)
        svc._serve_query_leases()
        assert not bad.replies and bad.errors and len(bad.errors[0]) < 400, bad.errors
    for params in ("lease_s=0", "lease_s=nan", "lease_s=inf", "lease_s=-3", "lease_s=x"):
        bad = pull(svc, bus, "lab", params)
        assert not bad.replies and "lease_s" in bad.errors[0], (params, bad.errors)
    assert len(svc.book.leases) == 2


def test_a_lease_over_max_lease_s_is_cut_to_it(service):
    svc, bus = service
    before = time.time_ns()
    got = pull(svc, bus, "lab", "lease_s=100000").replies[0]
    after = time.time_ns()
    assert before + 100 * 10**9 <= got.lease_expires_ns <= after + 100 * 10**9
    assert svc.book.leases[got.query_id].expires_ns == got.lease_expires_ns
    assert svc.metric_values()["leases_capped"] == 1
    within = pull(svc, bus, "other", "lease_s=50").replies[0]
    assert within.lease_expires_ns < got.lease_expires_ns and svc.counts["leases_capped"] == 1


def test_a_labeler_at_its_lease_cap_gets_nothing(service):
    svc, bus = service
    assert [len(pull(svc, bus, "lab").replies) for _ in range(3)] == [1, 1, 0]
    assert svc.metric_values()["leases_withheld"] == 1
    assert len(pull(svc, bus, "lab.alice").replies) == 1    # its own id: its own leases


def test_the_service_refuses_a_label_from_another_process_and_acks_why(service):
    from pbrl.bus.session import Received

    svc, bus = service
    q = pull(svc, bus, "lab.alice").replies[0]
    labels = bus.inboxes[bus.topics.labels_all]

    def send(source, topic_id):
        msg = label(q.query_id, topic_id)
        S.stamp(msg.header, "run-1", source, 0)
        labels.items.append(Received(bus.topics.labels(topic_id), msg))
        svc._take_labels()
        key, ack = bus.sent[-1]
        assert key == bus.topics.acks(topic_id)
        return ack

    forged = send("mallory", "lab.alice")
    assert not forged.accepted and forged.reason.startswith("source: labels/lab.alice was published by "
                                                            "process 'mallory'")
    assert svc.metric_values()["refused/labels/source"] == 1 and svc.metric_values()["refused"] == 1
    assert q.query_id in svc.book.pending
    ack = send("lab", "lab.alice")
    assert ack.accepted and ack.labels_total == 1 and q.query_id not in svc.book.pending
