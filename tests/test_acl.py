"""Per-role certificates and the router's access control (pbrl certs, pbrl router --acl), on
loopback with a real router process: what each role's certificate can and cannot get delivered."""

from __future__ import annotations

import time

import pytest
import zenoh

from pbrl.security import certs as C
from pbrl.bus import schema as S
from pbrl.bus.session import Bus
from pbrl.config import BusConfig, ConfigError

from conftest import free_port, wait_for_port

IDENTITIES = [("router", "router"), ("recorder", "recorder"), ("actor", "actor-0"),
              ("actor", "actor-1"), ("labeler", "labeler-oracle"), ("reward-service", "reward-service"),
              ("learner", "learner"), ("observer", "dash"), ("supervisor", "sup")]


@pytest.fixture(scope="module")
def acl_router(tmp_path_factory):
    """A router with the access control of every identity above; yields (endpoint, certdir)."""
    import subprocess
    import sys

    from conftest import REPO

    certdir = tmp_path_factory.mktemp("acl") / "certs"
    C.init(certdir)
    for role, pid in IDENTITIES:
        C.issue(certdir, role, pid, ["127.0.0.1"] if role == "router" else [])
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "pbrl.cli", "router", "--acl", str(certdir),
                               "--listen", endpoint], cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    try:
        wait_for_port(port)
        yield endpoint, certdir
    finally:
        router.terminate()
        router.wait(10)


def _bus(acl_router, role, pid, run="acl"):
    endpoint, certdir = acl_router
    return Bus(BusConfig(connect=[endpoint], certs=str(certdir)), run, role, pid)


def _drain(sub, settle_s=0.5) -> set[str]:
    time.sleep(settle_s)
    return {str(s.key_expr) for s in sub.inbox.drain(10_000)}


def test_an_actor_certificate_gets_only_its_own_trajectories_delivered(acl_router):
    with _bus(acl_router, "recorder", "recorder") as rec, _bus(acl_router, "actor", "actor-0") as actor:
        seen = rec.subscribe(rec.topics.everything, S.Label, capacity=1024)
        t = actor.topics
        forged = [t.labels("labeler-oracle"), t.policy_weights, t.reward_model, t.flow_credits,
                  t.traj("actor-1"), t.queries_issued, t.acks("labeler-oracle")]
        time.sleep(0.5)
        for _ in range(3):   # both plain puts and pbrl's cached publishers
            for key in [t.traj("actor-0"), *forged]:
                actor.session.put(key, b"forged")
        for key in [t.traj("actor-0"), *forged]:
            actor.publisher(key).put(S.Label(query_id="forged"))
        got = _drain(seen)
    assert t.traj("actor-0") in got              # its own stream goes through
    assert not got & set(forged), f"delivered despite the ACL: {sorted(got & set(forged))}"


def test_an_actor_certificate_cannot_answer_reward_predict_nor_the_learner_policy_latest(acl_router):
    with _bus(acl_router, "actor", "actor-0") as actor, _bus(acl_router, "observer", "dash") as dash, \
            _bus(acl_router, "reward-service", "reward-service") as service:
        fake = actor.serve(actor.topics.reward_predict)
        fake_latest = actor.serve(actor.topics.policy_latest)
        time.sleep(0.5)
        replies = list(dash.session.get(dash.topics.reward_predict, timeout=1.0))
        assert not replies and fake.get(timeout=0.2) is None
        assert not list(dash.session.get(dash.topics.policy_latest, timeout=1.0))
        assert fake_latest.get(timeout=0.2) is None
        # the reward service's certificate may answer it
        real = service.serve(service.topics.reward_predict)
        time.sleep(0.5)
        asked = dash.session.get(dash.topics.reward_predict, timeout=3.0)
        query = real.get(timeout=3.0)
        assert query is not None
        query.reply(query.key_expr, b"ok")
        query.drop()
        assert [r.ok.payload.to_bytes() for r in asked if r.ok is not None] == [b"ok"]


def test_a_labeler_certificate_cannot_put_trajectories_nor_label_as_another_labeler(acl_router):
    with _bus(acl_router, "recorder", "recorder") as rec, \
            _bus(acl_router, "labeler", "labeler-oracle") as lab:
        seen = rec.subscribe(rec.topics.everything, S.Label, capacity=1024)
        time.sleep(0.5)
        own = [lab.topics.labels("labeler-oracle"), lab.topics.labels("labeler-oracle.alice")]
        forged = [lab.topics.traj("actor-0"), lab.topics.labels("labeler-mistake"),
                  lab.topics.labels("labeler-oracle-2"), lab.topics.reward_model]
        for key in own + forged:
            lab.session.put(key, b"x")
        got = _drain(seen)
    assert set(own) <= got
    assert not got & set(forged), sorted(got & set(forged))


def test_a_liveliness_token_under_another_roles_key_is_not_seen(acl_router):
    with _bus(acl_router, "supervisor", "sup") as sup, _bus(acl_router, "actor", "actor-0") as actor:
        token = actor.session.liveliness().declare_token(actor.topics.status("learner", "learner"))
        time.sleep(0.5)
        members = sup.members()
        token.undeclare()
    assert actor.topics.status("actor", "actor-0") in members
    assert actor.topics.status("learner", "learner") not in members


def test_an_observer_reads_everything_and_changes_nothing(acl_router):
    with _bus(acl_router, "recorder", "recorder") as rec, _bus(acl_router, "observer", "dash") as dash, \
            _bus(acl_router, "actor", "actor-0") as actor:
        seen_by_dash = dash.inbox(dash.topics.everything, capacity=1024)
        seen = rec.subscribe(rec.topics.everything, S.Label, capacity=1024)
        time.sleep(0.5)
        actor.session.put(actor.topics.traj("actor-0"), b"x")
        dash.session.put(dash.topics.policy_weights, b"x")
        time.sleep(0.5)
        got_dash = {str(s.key_expr) for s in seen_by_dash.drain(1000)}
        got = _drain(seen, 0)
    assert actor.topics.traj("actor-0") in got_dash
    assert dash.topics.policy_weights not in got


def test_sessions_without_a_certificate_of_the_run_are_refused(acl_router, tmp_path):
    endpoint, certdir = acl_router
    with pytest.raises(ConfigError, match="cannot open a zenoh session"):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
        conf.insert_json5("transport/link/tls/root_ca_certificate", f'"{certdir / "ca.pem"}"')
        try:
            zenoh.open(conf).close()
        except zenoh.ZError as exc:
            raise ConfigError(f"cannot open a zenoh session: {exc}") from None
    other = tmp_path / "other-ca"
    C.init(other)
    C.issue(other, "actor", "actor-0")
    (other / "ca.pem").write_bytes((certdir / "ca.pem").read_bytes())   # trusts the real router
    with pytest.raises(ConfigError, match="cannot open a zenoh session"):
        Bus(BusConfig(connect=[endpoint], certs=str(other)), "acl", "actor", "actor-0")
    # a plain TCP client reaches nothing: the router listens on TLS only
    with pytest.raises(ConfigError, match="not TLS"):
        Bus(BusConfig(connect=[endpoint.replace("tls/", "tcp/")], certs=str(certdir)), "acl", "actor", "actor-0")


def test_certificates_name_their_role_and_id_and_keys_are_private(tmp_path):
    from cryptography import x509

    C.init(tmp_path)
    cert, key = C.issue(tmp_path, "actor", "actor-3")
    name = x509.load_pem_x509_certificate(cert.read_bytes()).subject.rfc4514_string()
    assert name == "CN=actor/actor-3"
    assert (key.stat().st_mode & 0o777) == 0o600 and ((tmp_path / "ca-key.pem").stat().st_mode & 0o777) == 0o600
    assert [i.common_name for i in C.issued(tmp_path)] == ["actor/actor-3"]
    with pytest.raises(ConfigError, match="not one of"):
        C.issue(tmp_path, "admin", "x")
    with pytest.raises(ConfigError, match="pbrl certs init"):
        C.issue(tmp_path / "empty", "actor", "a")


def test_one_table_of_roles_gives_the_certificates_the_grants_and_the_supervised_processes(tmp_path):
    from deploy.roles import ROLES as PROCESSES
    from pbrl.bus.topics import EVERYTHING, TOPIC_SCHEMAS, match
    from pbrl.roles import PROCESS_ROLES, ROLES
    from pbrl.security import acl

    assert set(PROCESSES) == set(PROCESS_ROLES) < set(ROLES)
    C.init(tmp_path)
    for role in ROLES:
        C.issue(tmp_path, role, "p-1")
        acl.grant(role)
    with pytest.raises(ValueError, match="no grant"):
        acl.grant("admin")
    # every key a grant names is one of pbrl.bus.topics' keys (its own id filled in)
    for role in ROLES:
        g = acl.grant(role)
        for key in (*g.put, *g.subscribe, *g.query, *g.serve):
            filled = key.replace("{id}", "p-1").replace("$*", "x")
            assert key == EVERYTHING or any(match(p, filled) for p in TOPIC_SCHEMAS), (role, key)
