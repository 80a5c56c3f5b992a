"""The human labeling page: real headless Chromium against a real labeler, fed by the
protocol-exact query server and by the real reward service."""

from __future__ import annotations

import http.client
import json
import logging
import os
import re
import signal
import socket
import ssl
import stat
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from pbrl.security import certs
from pbrl.bus import schema as S
from pbrl.bus.session import Bus
from pbrl.config import BusConfig, ConfigError

from conftest import free_port, wait_for_port
from labeler.config import LabelerConfig, page_notice, page_url
from labeler.web.security import page_tls, write_token_file
from labeler.web.server import MAX_HANDLERS, SOCKET_TIMEOUT_S
from test_labeler_scripted import start_server, wait_output

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def start_page(procs, router, run_id, *extra: str):
    """A human labeler with id ``web``; returns (process, port)."""
    proc = procs.pbrl("labeler", "--run", run_id, "--connect", router, "--teacher", "human",
                      "--id", "web", *extra, name="web")
    wait_output(procs, proc, "labeling page on", 60)
    port = int(re.search(r"labeling page on https?://[^:]+:(\d+)/", procs.output(proc)).group(1))
    wait_for_port(port)
    return proc, port


def request(port: int, path: str, token: str | None = None, body: dict | None = None,
            host: str | None = None, tls: ssl.SSLContext | None = None) -> tuple[int, bytes]:
    """``tls``: over HTTPS to 127.0.0.1, verified with this context."""
    headers = {"X-Pbrl-Token": token} if token else {}
    if host:
        headers["Host"] = host
    data = None
    if body is not None:
        data = json.dumps(body).encode()
        headers["Content-Type"] = "application/json"
    scheme = "https" if tls else "http"
    req = urllib.request.Request(f"{scheme}://127.0.0.1:{port}{path}", data=data, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=10, context=tls) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def exchange(port: int, data: bytes) -> bytes:
    """Send raw bytes, return everything the page answers until it closes the connection."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as conn:
        conn.sendall(data)
        out = b""
        while chunk := conn.recv(65536):
            out += chunk
    return out


def post_head(length: str | None) -> bytes:
    head = "POST /api/join HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
    if length is not None:
        head += f"Content-Length: {length}\r\n"
    return (head + "\r\n").encode()


@pytest.mark.timeout(60)
def test_malformed_bodies_and_names_are_refused_and_the_page_goes_on(procs, router, run_id):
    _, port = start_page(procs, router, run_id, "--port", "0")
    for length in ("-1", "-4096", None, "12abc", " "):
        answer = exchange(port, post_head(length) + b'{"name": "mallory"}')
        assert answer.startswith(b"HTTP/1.1 400 "), (length, answer)
        assert b"non-negative number" in answer, answer
    answer = exchange(port, post_head("5000") + b"{" + b" " * 4998 + b"}")
    assert answer.startswith(b"HTTP/1.1 413 ") and b"at most 4096" in answer, answer

    for name in ("alice\n", "alice\r\n", "\nalice", "a" * 33):
        status, body = request(port, "/api/join", body={"name": name})
        assert status == 400 and b"name must be 1-32 letters" in body, (name, body)
    status, body = request(port, "/api/join", body={"name": "alice"})
    assert status == 200 and json.loads(body)["labeler_id"] == "web.alice"
    assert request(port, "/api/status")[0] == 200


@pytest.mark.timeout(90)
def test_a_stalled_client_is_dropped_and_does_not_hold_up_others(procs, router, run_id):
    _, port = start_page(procs, router, run_id, "--port", "0")
    slow = socket.create_connection(("127.0.0.1", port), timeout=3 * SOCKET_TIMEOUT_S)
    try:
        slow.sendall(post_head("40") + b'{"name": ')   # half of the body, then nothing
        stalled_at = time.monotonic()
        for _ in range(5):
            began = time.monotonic()
            assert request(port, "/api/status")[0] == 200
            assert time.monotonic() - began < 2
        assert slow.recv(1024) == b"", "the stalled connection got an answer instead of being closed"
        held = time.monotonic() - stalled_at
        assert SOCKET_TIMEOUT_S - 1 <= held <= SOCKET_TIMEOUT_S + 5, held
    finally:
        slow.close()
    assert request(port, "/api/status")[0] == 200


@pytest.mark.timeout(60)
def test_connections_beyond_the_limit_get_503_until_one_frees(procs, router, run_id):
    _, port = start_page(procs, router, run_id, "--port", "0")
    held = []
    try:
        for _ in range(MAX_HANDLERS):
            conn = socket.create_connection(("127.0.0.1", port), timeout=10)
            conn.sendall(b"GET /api/sta")   # a handler thread waits for the rest of the line
            held.append(conn)
        status, body = request(port, "/api/status")
        assert status == 503 and b"try again" in body, body
    finally:
        for conn in held:
            conn.close()
    deadline = time.monotonic() + 5
    while request(port, "/api/status")[0] != 200:
        assert time.monotonic() < deadline, "the page did not serve again once the connections closed"
        time.sleep(0.1)


def page_cert(tmp_path: Path, *hosts: str) -> tuple[Path, Path, ssl.SSLContext]:
    """A run CA in tmp_path/certs and a page certificate it issued for ``hosts``: (cert, key, a
    client context that trusts that CA only)."""
    ca = certs.init(tmp_path / "certs")
    cert, key = certs.issue(tmp_path / "certs", "labeler", "web", hosts=list(hosts))
    return cert, key, ssl.create_default_context(cafile=str(ca))


def read_token(path: Path) -> str:
    assert stat.S_IMODE(path.stat().st_mode) == 0o600, oct(path.stat().st_mode)
    return path.read_text().strip()


@pytest.mark.timeout(60)
def test_off_loopback_the_page_is_https_with_a_certificate_of_the_run_ca(procs, router, run_id, tmp_path):
    """Bound to 0.0.0.0 (not loopback) with --tls-cert/--tls-key issued by a pbrl CA: the page
    answers over HTTPS to a client that verifies it with that CA (the name it dials is in the
    SAN), plain HTTP gets no page, and the token is in a 0600 file, not in the log."""
    cert, key, tls = page_cert(tmp_path, "127.0.0.1")
    port = free_port()
    token_file = tmp_path / "web.token"
    proc, _ = start_page(procs, router, run_id, "--host", "0.0.0.0", "--port", str(port),
                         "--tls-cert", str(cert), "--tls-key", str(key), "--token-file", str(token_file))
    out = procs.output(proc)
    assert f"labeling page on https://127.0.0.1:{port}/ (bound to 0.0.0.0, certificate {cert})\n" in out
    wait_output(procs, proc, f"token in {token_file} (mode 0600)", 10)
    token = read_token(token_file)
    assert len(token) >= 20 and token not in procs.output(proc)

    stalled = socket.create_connection(("127.0.0.1", port), timeout=10)   # never says hello
    began = time.monotonic()
    with socket.create_connection(("127.0.0.1", port), timeout=10) as raw, \
            tls.wrap_socket(raw, server_hostname="127.0.0.1") as conn:
        assert conn.version() in ("TLSv1.2", "TLSv1.3")
        assert dict(x[0] for x in conn.getpeercert()["subject"])["commonName"] == "labeler/web"
    with pytest.raises((OSError, http.client.HTTPException)):   # plain HTTP: the connection closes
        request(port, "/api/status", token=token)
    with pytest.raises(urllib.error.URLError, match="CERTIFICATE_VERIFY_FAILED"):
        request(port, "/api/status", token=token, tls=ssl.create_default_context())  # not the run's CA
    with pytest.raises(ssl.SSLCertVerificationError):   # a name the certificate does not carry
        with socket.create_connection(("127.0.0.1", port), timeout=10) as raw:
            tls.wrap_socket(raw, server_hostname="elsewhere.example").close()

    status, body = request(port, "/api/status", tls=tls)
    assert status == 401 and b"token required" in body
    assert request(port, "/api/status", token="wrong", tls=tls)[0] == 403
    assert request(port, "/api/join", body={"name": "mallory"}, tls=tls)[0] == 401
    assert request(port, "/api/next?key=x&wait=0", tls=tls)[0] == 401
    assert request(port, "/api/clip?key=x&query=q-0000&side=left", tls=tls)[0] == 401
    assert request(port, "/api/label", body={"key": "x", "query_id": "q", "choice": "left"}, tls=tls)[0] == 401
    status, page = request(port, "/", tls=tls)   # the page shell holds no data: it asks for the token
    assert status == 200 and b'id="token"' in page
    status, body = request(port, "/api/status", token=token, tls=tls)
    assert status == 200 and json.loads(body)["labeler"] == "web"
    status, body = request(port, "/api/join", token=token, body={"name": "bad name!"}, tls=tls)
    assert status == 400 and b"name must be 1-32 letters" in body
    status, body = request(port, "/api/join", token=token, body={"name": "alice"}, tls=tls)
    assert status == 200 and json.loads(body)["labeler_id"] == "web.alice"   # labels as <id>.<name>
    assert time.monotonic() - began < SOCKET_TIMEOUT_S, "a client that never handshook held the page up"
    stalled.close()


@pytest.mark.timeout(60)
def test_off_loopback_without_a_certificate_is_refused_unless_insecure_http(procs, router, run_id, tmp_path):
    token_file = tmp_path / "web.token"
    proc = procs.pbrl("labeler", "--run", run_id, "--connect", router, "--teacher", "human", "--id", "web",
                      "--host", "0.0.0.0", "--port", "0", "--token-file", str(token_file), name="refused")
    assert procs.wait(proc, 30) == 2
    out = procs.output(proc)
    assert "pbrl labeler: error: the labeling page on 0.0.0.0 (off loopback) is served over HTTPS, " \
           "and no certificate is given: pass --tls-cert FILE --tls-key FILE, or the run's " \
           "certificates with --certs DIR" in out, out
    assert "pbrl certs issue DIR --role labeler --id web --host ADDRESS" in out and "--insecure-http" in out
    assert "labeling page on http" not in out and not token_file.exists()

    token_file.write_text("an old token, readable by all\n")
    token_file.chmod(0o644)
    proc, port = start_page(procs, router, run_id, "--host", "0.0.0.0", "--port", "0",
                            "--token-file", str(token_file), "--insecure-http", "--token", "s3cret-token")
    out = procs.output(proc)
    assert "INSECURE: the labeling page on 0.0.0.0 is served over PLAIN HTTP (--insecure-http)" in out
    assert f"labeling page on http://127.0.0.1:{port}/ (bound to 0.0.0.0)" in out
    wait_output(procs, proc, f"token in {token_file} (mode 0600)", 10)
    assert read_token(token_file) == "s3cret-token" and "s3cret-token" not in procs.output(proc)
    assert "was readable by others (mode 644): replaced by a 0600 one" in procs.output(proc)
    assert request(port, "/api/status")[0] == 401
    assert request(port, "/api/status", token="s3cret-token")[0] == 200


@pytest.fixture
def tls_router(procs, tmp_path):
    """A pbrl router with access control over the run CA in tmp_path/certs, whose labeler/web
    certificate names 127.0.0.1; yields (endpoint, certs folder)."""
    folder = tmp_path / "certs"
    certs.init(folder)
    certs.issue(folder, "router", "router", hosts=["127.0.0.1"])
    certs.issue(folder, "labeler", "web")   # what the bus needs: no address, no serverAuth
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    procs.pbrl("router", "--acl", str(folder), "--listen", endpoint, name="router")
    wait_for_port(port)
    return endpoint, folder


@pytest.mark.timeout(90)
def test_off_loopback_the_page_uses_the_labelers_own_certificate_from_the_certs_folder(
        procs, run_id, tmp_path, tls_router):
    """With --certs the page serves the labeler's own certificate when it names the address; one
    issued without it (the bus's) is refused with the command that issues the right one."""
    endpoint, folder = tls_router
    common = ["labeler", "--run", run_id, "--certs", str(folder), "--connect", endpoint, "--teacher",
              "human", "--id", "web", "--port", "0", "--token-file", str(tmp_path / "web.token")]
    proc = procs.pbrl(*common, "--host", "0.0.0.0", name="refused")
    assert procs.wait(proc, 30) == 2
    assert f"names no address the page can be opened at (it names web.labeler.pbrl): issue one that " \
           f"names the address annotators open the page at with `pbrl certs issue {folder} --role " \
           f"labeler --id web --host ADDRESS`" in procs.output(proc), procs.output(proc)

    certs.issue(folder, "labeler", "web", hosts=["127.0.0.1"])
    proc = procs.pbrl(*common, "--host", "0.0.0.0", name="web")
    wait_output(procs, proc, "token in", 60)
    port = int(re.search(r"labeling page on https://127\.0\.0\.1:(\d+)/ \(bound to 0\.0\.0\.0, "
                         r"certificate \S+labeler/web\.pem\)", procs.output(proc)).group(1))
    tls = ssl.create_default_context(cafile=str(certs.ca_path(folder)))
    token = read_token(tmp_path / "web.token")
    status, body = request(port, "/api/join", token=token, body={"name": "bob"}, tls=tls)
    assert status == 200 and json.loads(body)["labeler_id"] == "web.bob", body


def test_page_tls_choice_of_certificate(tmp_path, caplog):
    """In process: which certificate the page serves, and what it refuses, for each bind."""
    folder = tmp_path / "certs"
    certs.init(folder)
    certs.issue(folder, "labeler", "web")

    def tls_for(host: str, certs_dir: str = str(folder), **keys):
        return page_tls(LabelerConfig(teacher="human", host=host, **keys), certs_dir, "web")

    assert tls_for("127.0.0.1") is None and tls_for("localhost", "") is None   # loopback: plain HTTP
    with pytest.raises(ConfigError, match=re.escape(
            f"web.pem does not name 10.1.2.3 (it names web.labeler.pbrl): issue one that names the "
            f"address annotators open the page at with `pbrl certs issue {folder} --role labeler "
            f"--id web --host 10.1.2.3`")):
        tls_for("10.1.2.3")
    with pytest.raises(ConfigError, match=r"labeler/other\.pem is missing: .*--id other --host 10\.1\.2\.3`"):
        page_tls(LabelerConfig(teacher="human", host="10.1.2.3"), str(folder), "other")
    with pytest.raises(ConfigError, match="no certificate is given: pass --tls-cert FILE --tls-key FILE"):
        tls_for("10.1.2.3", "")
    with caplog.at_level(logging.WARNING, "labeler.web"):
        assert tls_for("10.1.2.3", insecure_http=True) is None
        assert tls_for("10.1.2.3", "", insecure_http=True) is None
    assert caplog.text.count("served over PLAIN HTTP (--insecure-http)") == 2

    certs.issue(folder, "labeler", "web", hosts=["10.1.2.3", "labeler.example"])
    for host in ("10.1.2.3", "labeler.example", "LABELER.example", "0.0.0.0", "::"):
        got = tls_for(host)
        assert got is not None and got.cert == folder / "labeler" / "web.pem", host
        assert isinstance(got.context, ssl.SSLContext) and "10.1.2.3" in got.names
    with pytest.raises(ConfigError, match="does not name 10.1.2.4"):
        tls_for("10.1.2.4")

    own, own_key, _ = page_cert(tmp_path / "given", "127.0.0.1")   # a certificate the user gives wins
    for host in ("127.0.0.1", "10.9.9.9"):
        got = tls_for(host, tls_cert=str(own), tls_key=str(own_key))
        assert got is not None and got.cert == own
    with pytest.raises(ConfigError, match=r"--tls-cert/--tls-key: .*nothing\.pem is missing"):
        tls_for("10.9.9.9", tls_cert=str(tmp_path / "nothing.pem"), tls_key=str(own_key))
    with pytest.raises(ConfigError, match="labeler.tls_key must be given with"):
        LabelerConfig(teacher="human", tls_cert=str(own))


def test_the_token_file_is_created_0600_and_replaces_a_readable_one(tmp_path, caplog):
    old_umask = os.umask(0)   # the mode comes from the file's creation, not from the umask
    try:
        path = write_token_file(tmp_path / "a.token", "tok-1")
        assert path == tmp_path / "a.token" and read_token(path) == "tok-1"
        path.chmod(0o666)
        link_target = tmp_path / "elsewhere"
        with caplog.at_level(logging.WARNING, "labeler.web"):
            assert read_token(write_token_file(path, "tok-2")) == "tok-2"
        assert "was readable by others (mode 666)" in caplog.text
        (tmp_path / "b.token").symlink_to(link_target)   # a link is replaced, its target not written
        assert read_token(write_token_file(tmp_path / "b.token", "tok-3")) == "tok-3"
        assert not link_target.exists() and not (tmp_path / "b.token").is_symlink()
    finally:
        os.umask(old_umask)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.token", "b.token"]   # no temporary left
    with pytest.raises(ConfigError, match="is a folder"):
        write_token_file(tmp_path, "tok")


def test_the_printed_urls_say_https_where_the_page_is_tls():
    assert page_url("0.0.0.0", 8443, tls=True) == "https://127.0.0.1:8443/"
    assert page_url("::", 8000) == "http://[::1]:8000/"
    base = {"host": "127.0.0.1", "port": 8000, "token": "", "tls_cert": "", "insecure_http": False}
    log = Path("runs/r/logs/labeler-human.log")
    assert page_notice(base, "labeler-human", log) == "labeling page (labeler-human): http://127.0.0.1:8000/"
    assert page_notice({**base, "tls_cert": "page.pem"}, "labeler-human", log).startswith(
        "labeling page (labeler-human): https://127.0.0.1:8000/")
    assert page_notice({**base, "host": "0.0.0.0"}, "labeler-human", log) == (
        "labeling page (labeler-human): https://127.0.0.1:8000/ (the page asks for the token in "
        f"labeler-human.token; see {log})")
    assert page_notice({**base, "host": "10.0.0.5", "insecure_http": True, "token_file": "/s/t"},
                       "labeler-human", log).startswith(
        "labeling page (labeler-human): http://10.0.0.5:8000/ (the page asks for the token in /s/t;")


@pytest.mark.timeout(60)
def test_loopback_bind_refuses_other_host_names(procs, router, run_id):
    """A page on another site cannot reach a loopback labeler through a DNS name of its own."""
    _, port = start_page(procs, router, run_id, "--port", "0")
    assert request(port, "/api/status")[0] == 200
    assert request(port, "/api/status", host=f"evil.example:{port}")[0] == 403
    status, body = request(port, "/api/label", body={"key": "nobody", "query_id": "q", "choice": "up"})
    assert status == 404 and b"join again" in body


@pytest.mark.timeout(120)
def test_queries_that_cannot_be_shown_are_refused_and_the_page_goes_on(procs, router, run_id):
    """An env id that would import a module (``module:Env``) is refused as it arrives, never
    made; a registered env the page cannot render is declined and the annotator's page says
    why; the next query is shown and labeled."""
    server = start_server(procs, router, run_id, 4, "--claim-env-id", "not.a.module:Env",
                          "--claim-env-id", "CartPole-v1")
    labeler, port = start_page(procs, router, run_id, "--port", "0")
    status, body = request(port, "/api/join", body={"name": "alice"})
    key = json.loads(body)["key"]
    errors, shown = [], None
    deadline = time.monotonic() + 60
    while shown is None:
        assert time.monotonic() < deadline, errors
        status, body = request(port, f"/api/next?key={key}&wait=5")
        assert status == 200, body
        reply = json.loads(body)
        errors += [reply["render_error"]] if "render_error" in reply else []
        shown = reply.get("query")
    assert shown["query_id"] == "q-0002", shown
    assert "'not.a.module:Env' is not an env pbrl can build" in procs.output(labeler)
    assert len(errors) == 1 and errors[0].startswith("query q-0001 could not be shown (skipped)")
    # HalfCheetah's segments (qpos of 9, obs of 17) claimed to be CartPole's
    assert "neither re-rendered nor re-simulated" in errors[0] and "wrong env_id?" in errors[0], errors
    assert json.loads(request(port, "/api/status")[1])["render_errors"] == 1
    wait_output(procs, server, "label q-0001 by web.alice (human) SKIP", 10)
    assert "label q-0000" not in procs.output(server)

    status, body = request(port, "/api/label", body={"key": key, "query_id": "q-0002", "choice": "left"})
    assert status == 200 and json.loads(body)["accepted"] is True, body


@pytest.fixture
def chromium(tmp_path):
    """A real headless Debian Chromium driven by playwright (never playwright's own browser)."""
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is missing: apt-get install chromium (as .ci/run does)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed: pip install playwright==1.66.0 (as .ci/run does)")
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp_path / "chromium-profile"), executable_path=CHROMIUM, headless=True,
            args=CHROMIUM_ARGS, bypass_csp=True,  # CSP forbids eval, which wait_for_function uses
            ignore_https_errors=True)  # the page off loopback is HTTPS from a run CA it does not know
        try:
            yield context
        finally:
            context.close()


def frames_of(page, side: str, count: int = 4, pause: float = 0.3) -> list[str]:
    out = []
    for _ in range(count):
        out.append(page.evaluate(f"document.getElementById('clip-{side}').toDataURL('image/png')"))
        time.sleep(pause)
    return out


def join(context, url: str, name: str):
    page = context.new_page()
    page.goto(url)
    page.fill("#name", name)
    page.click("#join button[type=submit]")
    page.wait_for_function("window.pbrl.current !== null", timeout=45_000)
    return page


@pytest.mark.timeout(120)
def test_person_labels_right_in_chromium_and_the_label_reaches_the_bus(procs, router, run_id, chromium):
    with Bus(BusConfig(connect=[router]), run_id, role="tester", process_id="tester") as bus:
        labels = bus.subscribe(bus.topics.labels_all, S.Label)
        start_server(procs, router, run_id, 6)
        _, port = start_page(procs, router, run_id, "--port", "0")
        url = f"http://127.0.0.1:{port}/"

        alice = join(chromium, url, "alice")
        shown = alice.evaluate("window.pbrl.current")
        assert alice.evaluate("window.pbrl.labelerId") == "web.alice"
        for side in ("left", "right"):
            frames = frames_of(alice, side)
            assert len(set(frames)) >= 2, f"the {side} clip is not playing"
            size = alice.evaluate(f"[document.getElementById('clip-{side}').width,"
                                  f" document.getElementById('clip-{side}').height]")
            assert size == [240, 240]
        assert alice.is_enabled("#btn-right")
        assert "Which clip shows the better behaviour?" in alice.inner_text("main")

        bob = join(chromium, url, "bob")  # a second annotator holds its own leases
        assert bob.evaluate("window.pbrl.current.query_id") != shown["query_id"]

        alice.keyboard.press("ArrowRight")
        got = labels.get(timeout=15)
        assert got is not None, "no label on the bus after pressing →"
        label = got.msg
        assert got.key == bus.topics.labels("web.alice")
        assert (label.query_id, label.choice, label.labeler_id, label.teacher) == \
            (shown["query_id"], S.Choice.RIGHT, "web.alice", "human")
        assert label.model_version == 7 and label.response_time_s > 0

        alice.wait_for_function("document.getElementById('status').textContent === 'Saved.'",
                                timeout=15_000)
        alice.wait_for_function("document.getElementById('progress').textContent"
                                ".startsWith('you: 1 labels')", timeout=15_000)
        alice.wait_for_function("window.pbrl.current !== null"
                                f" && window.pbrl.current.query_id !== '{shown['query_id']}'",
                                timeout=45_000)

        bob.keyboard.press("ArrowLeft")
        got = labels.get(timeout=15)
        assert got is not None and (got.msg.labeler_id, got.msg.choice) == ("web.bob", S.Choice.LEFT)
        assert got.msg.query_id != label.query_id


@pytest.mark.timeout(180)
def test_person_labels_queries_of_the_real_reward_service(procs, router, run_id, chromium, tmp_path):
    """The whole path with no stand-in: actor chunks -> reward service queries -> page -> label
    -> the service's ack shown in the page."""
    with Bus(BusConfig(connect=[router]), run_id, role="tester", process_id="tester") as bus:
        labels = bus.subscribe(bus.topics.labels_all, S.Label)
        acks = bus.subscribe(bus.topics.acks("web.carol"), S.LabelAck)
        procs.pbrl("reward-service", "--run", run_id, "--connect", router, "--state-dir",
                   str(tmp_path / "state"), "--set", "acquisition_size=4", name="reward-service")
        procs.pbrl("actor", "--run", run_id, "--connect", router, "--env", "HalfCheetah-v5",
                   "--seed-steps", "1000000", "--set", "window_chunks=1000", name="actor-0")
        _, port = start_page(procs, router, run_id, "--port", "0")
        carol = join(chromium, f"http://127.0.0.1:{port}/", "carol")
        shown = carol.evaluate("window.pbrl.current")
        assert len(set(frames_of(carol, "left"))) >= 2, "the left clip is not playing"
        carol.keyboard.press("ArrowRight")
        got = labels.get(timeout=20)
        assert got is not None, "no label on the bus after pressing →"
        assert (got.msg.query_id, got.msg.choice, got.msg.labeler_id) == (
            shown["query_id"], S.Choice.RIGHT, "web.carol")
        ack = acks.get(timeout=20)
        assert ack is not None and ack.msg.accepted and ack.msg.query_id == shown["query_id"], ack
        carol.wait_for_function("document.getElementById('status').textContent === 'Saved.'",
                                timeout=15_000)


INSTRUCTIONS = 'prefer the clip that runs forward faster <b>without</b> flipping & "falling"'


def playback_advance(page, seconds: float = 1.0) -> float:
    """Clip seconds played over ``seconds`` of wall time."""
    before = page.evaluate("window.pbrl.playback.position_s")
    time.sleep(seconds)
    return page.evaluate("window.pbrl.playback.position_s") - before


@pytest.mark.timeout(120)
def test_page_shows_the_task_the_budget_and_replays_clips_slower(procs, router, run_id, chromium):
    """The URL is printed at start; the page on loopback asks no token; the run's instructions
    stand above the clips as text; the budget's progress comes from the service's acks; a person
    can slow the clips down and replay them from the start."""
    start_server(procs, router, run_id, 6)    # budget_total 100
    proc, port = start_page(procs, router, run_id, "--port", "0", "--instructions", INSTRUCTIONS)
    url = f"http://127.0.0.1:{port}/"
    assert procs.output(proc).startswith(f"labeling page on {url} (bound to 127.0.0.1)\n")
    page = chromium.new_page()
    page.goto(url)
    page.wait_for_function("document.getElementById('name') !== null")
    assert not page.is_visible("#token"), "the token field shows on a loopback page that needs none"
    page.fill("#name", "erin")
    page.click("#join button[type=submit]")
    page.wait_for_function("window.pbrl.current !== null", timeout=45_000)

    assert page.inner_text("#instructions") == f"Task: {INSTRUCTIONS}"
    assert page.eval_on_selector("#instructions", "e => e.children.length") == 0, "markup was rendered"
    assert page.locator("#instructions").bounding_box()["y"] < page.locator("#clip-left").bounding_box()["y"]
    assert page.inner_text("#progress") == "you: 0 labels · run: no labels acknowledged yet"
    assert not page.is_visible("#budget-bar")

    assert page.get_attribute(".speed[data-speed='1']", "aria-pressed") == "true"
    assert 0.7 < playback_advance(page) < 1.3
    page.click(".speed[data-speed='0.25']")
    assert page.get_attribute(".speed[data-speed='0.25']", "aria-pressed") == "true"
    assert page.get_attribute(".speed[data-speed='1']", "aria-pressed") == "false"
    assert 0.15 < playback_advance(page) < 0.35
    frames_slow = len(set(frames_of(page, "left", count=3, pause=0.3)))
    assert frames_slow >= 2, "the clip stopped instead of playing slower"
    page.click("#btn-replay")
    assert page.evaluate("window.pbrl.playback.position_s") < 0.1
    page.wait_for_function("document.getElementById('clip-left').dataset.frame === '0'", timeout=5_000)
    page.keyboard.press("r")
    assert page.evaluate("window.pbrl.playback.position_s") < 0.1

    page.keyboard.press("ArrowLeft")
    page.wait_for_function("document.getElementById('progress').textContent"
                           ".startsWith('you: 1 labels · run: 1 / 100 labels (1%), ')", timeout=15_000)
    assert re.fullmatch(r"you: 1 labels · run: 1 / 100 labels \(1%\), \d+ queries waiting",
                        page.inner_text("#progress")), page.inner_text("#progress")
    assert page.is_visible("#budget-bar")
    assert page.eval_on_selector("#budget-bar", "e => [e.value, e.max]") == [1, 100]
    page.wait_for_function("window.pbrl.current !== null", timeout=45_000)
    assert page.evaluate("window.pbrl.playback.speed") == 0.25, "the chosen speed did not carry over"


@pytest.mark.timeout(60)
def test_the_token_field_shows_where_the_page_needs_a_token(procs, router, run_id, chromium, tmp_path):
    cert, key, _ = page_cert(tmp_path, "127.0.0.1")
    port = free_port()
    start_page(procs, router, run_id, "--host", "0.0.0.0", "--port", str(port), "--tls-cert", str(cert),
               "--tls-key", str(key), "--token-file", str(tmp_path / "web.token"))
    page = chromium.new_page()
    page.goto(f"https://127.0.0.1:{port}/")
    page.wait_for_selector("#token", state="visible", timeout=10_000)
    assert "needs its token" in page.inner_text("#join-error")


@pytest.mark.timeout(120)
def test_pbrl_local_prints_the_labeling_page_url_at_start(procs, tmp_path):
    port = free_port()
    local = procs.pbrl("local", "--runs-dir", str(tmp_path / "runs"), "--run", "page", "--teacher", "human",
                       "--steps", "2000", "--budget", "10", "--set", f"labeler.port={port}",
                       "--set", "labeler.instructions=prefer the upright pendulum", name="local")
    url = f"http://127.0.0.1:{port}/"
    wait_output(procs, local, f"labeling page (labeler-human): {url}\n", 30)
    deadline = time.monotonic() + 60
    while True:   # the printed URL is the page the run's labeler serves
        try:
            status, body = request(port, "/api/status")
            break
        except OSError:
            assert local.poll() is None, procs.output(local)
            assert time.monotonic() < deadline, f"nothing serves {url}:\n{procs.output(local)[-3000:]}"
            time.sleep(0.2)
    assert status == 200 and json.loads(body) == {
        "labeler": "labeler-human", "prefetch": 1, "render_errors": 0,
        "instructions": "prefer the upright pendulum"}, body
    procs.stop(local, signal.SIGINT, timeout=60)
