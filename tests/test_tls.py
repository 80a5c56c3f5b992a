"""zenoh over TLS with client certificates, configured as deploy/TLS.md says."""

from __future__ import annotations

import shutil
import subprocess

import pytest
import yaml

from pbrl import schema as S
from pbrl.bus import Bus
from pbrl.config import BusConfig, ConfigError

from conftest import REPO, free_port, wait_for_port


@pytest.fixture
def tls_files(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    certs = tmp_path / "certs"
    subprocess.run(["bash", str(REPO / "deploy/tls/make-certs.sh"), "localhost", str(certs)], check=True,
                   capture_output=True)
    out = {}
    for name in ("router", "client"):
        text = (REPO / "deploy/tls" / f"{name}.json5").read_text().replace("deploy/tls/certs", str(certs))
        (tmp_path / f"{name}.json5").write_text(text)
        out[name] = tmp_path / f"{name}.json5"
    return out


def test_roles_talk_through_a_tls_router_and_a_client_without_a_certificate_is_refused(
        procs, tmp_path, tls_files, run_id):
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    (tmp_path / "router.yaml").write_text(yaml.safe_dump({"zenoh_config": str(tls_files["router"])}))
    procs.pbrl("router", "--config", str(tmp_path / "router.yaml"), "--listen", endpoint, name="router")
    wait_for_port(port)
    cfg = BusConfig(connect=[endpoint], zenoh_config=str(tls_files["client"]))
    with Bus(cfg, run_id, "labeler", "sub") as sub_bus, Bus(cfg, run_id, "labeler", "pub") as pub_bus:
        sub = sub_bus.subscribe(sub_bus.topics.labels("pub"), S.Label)
        pub = pub_bus.publisher(pub_bus.topics.labels("pub"))
        got = None
        for i in range(50):   # until the subscription has propagated through the router
            pub.put(S.Label(query_id=f"q{i}", choice=S.Choice.LEFT))
            got = sub.get(timeout=0.2)
            if got is not None:
                break
        assert got is not None and got.msg.choice == S.Choice.LEFT
    plain = tmp_path / "no-cert.json5"
    plain.write_text('{ transport: { link: { tls: { root_ca_certificate: "%s" } } } }'
                     % (tmp_path / "certs" / "ca.pem"))
    with pytest.raises(ConfigError, match="cannot open a zenoh session"):
        Bus(BusConfig(connect=[endpoint], zenoh_config=str(plain)), run_id, "actor", "intruder")
