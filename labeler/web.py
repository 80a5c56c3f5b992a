"""The human labeling page: ``pbrl labeler --teacher human --port 8000``.

Each annotator opens the page, gives a name and labels as ``<labeler id>.<name>``: that id holds
its own leases at the reward service, so no query is shown to two annotators at once. A single
supplier thread pulls queries for every active annotator and renders them (the GL contexts live in
that thread), keeping ``prefetch`` queries ready beyond the one on screen, so after the first query
a person does not wait for a render.

HTTP API (JSON; every /api request carries ``X-Pbrl-Token`` when a token is set):

    POST /api/join   {"name": "alice", "key": optional, to resume}  -> {"key", "labeler_id"}
    GET  /api/status                 -> {"labeler", "prefetch", "render_errors", "instructions"}
    GET  /api/next?key=K&wait=S      -> {"query": {...}} or {"waiting": true}; long-polls S seconds;
                                        "render_error" once when a query for K could not be shown
    GET  /api/clip?key=K&query=Q&side=left|right                     -> the clip's JPEG strip
    POST /api/label  {"key", "query_id", "choice": "left|right|equal|skip"} -> the service's ack

The page itself (``/``, ``/static/...``) holds no data and loads without the token, so that it can
ask for one. Binding to a non-loopback address without a token generates one. The token (given or
generated) is never printed: it is written to ``token_file`` (default ``./<labeler id>.token``),
created 0600 (an existing file is replaced by a new 0600 one), and the log names that file.

HTTPS: off loopback the page is served over TLS only (the token and the labels cross the network).
Its certificate is ``tls_cert``/``tls_key`` (--tls-cert/--tls-key) when given, else the labeler's
own certificate in the bus's certs folder (``--certs DIR``: DIR/labeler/<id>.pem), which must name
the bound host (``pbrl certs issue DIR --role labeler --id ID --host ADDRESS``; for a wildcard bind,
some address besides its pbrl name). Without a usable certificate it refuses to start, unless
``insecure_http`` (--insecure-http) allows plain HTTP, with a warning. On loopback the page is plain
HTTP (a browser on the same host) unless ``tls_cert`` is given. The TLS handshake runs in the
connection's handler thread (with SOCKET_TIMEOUT_S), so a client that never finishes it holds up
no one else; a plain HTTP request to a TLS page gets its connection closed.

What it refuses: a body without a non-negative ``Content-Length`` of at most 4 KiB; a name that is
not 1-32 of ``[A-Za-z0-9_-]`` (nothing after it, not even a newline). A connection that stalls
for SOCKET_TIMEOUT_S is dropped, and past MAX_HANDLERS connections at once the next one gets 503.
A query whose env id pbrl cannot build never gets here (QueryDesk.pull refuses it: an id like
``module:Env`` would import that module); one that cannot be rendered (labeler/render.py: neither
physics state nor a reset seed, an env that is not deterministic from its seed and actions) is
declined (SKIP) and the annotator's page is told why.

The page shows the run's ``instructions`` above the clips (as text), the budget's progress from
the service's acks (labels_total / budget_total, queue length), and lets a person replay the clips
or slow them down (0.25x, 0.5x, 1x).
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import logging
import os
import re
import secrets
import ssl
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from pbrl.bus.session import Bus, BusClosed
from pbrl.config import ConfigError
from pbrl.process import StopSignal
from pbrl.bus.schema import Choice, PreferenceQuery

from labeler.config import LabelerConfig, default_token_file, is_loopback, page_url
from labeler.queries import QueryDesk
from labeler.render import Clip, ClipRenderer

log = logging.getLogger("labeler.web")

STATIC = Path(__file__).with_name("static")
_STATIC_FILES = {"/": ("index.html", "text/html; charset=utf-8"),
                 "/static/page.js": ("page.js", "text/javascript; charset=utf-8"),
                 "/static/page.css": ("page.css", "text/css; charset=utf-8")}
_NAME = re.compile(r"[A-Za-z0-9_-]{1,32}")   # fullmatch: "$" would let a trailing newline in
_CONTENT_LENGTH = re.compile(r"[0-9]+")
_MAX_BODY = 4096
_CHOICES = {"left": Choice.LEFT, "right": Choice.RIGHT, "equal": Choice.EQUAL, "skip": Choice.SKIP}
_LEASE_MARGIN_NS = 5_000_000_000  # a prepared query this close to its lease's end is not shown
_MAX_WAIT_S = 20.0
SOCKET_TIMEOUT_S = 10.0   # a client that sends or reads nothing for this long is dropped
MAX_HANDLERS = 16         # connections handled at once; the next one gets 503
_WILDCARDS = ("0.0.0.0", "::", "")


@dataclass
class PageTLS:
    """The page's server-side TLS: the context and the host names its certificate carries."""

    context: ssl.SSLContext
    cert: Path
    names: list[str]   # the certificate's subjectAltName entries (IP addresses and DNS names)


def _cert_names(cert_file: Path) -> tuple[list[str], bool]:
    """(the SAN's IP addresses and DNS names, whether it may serve TLS: serverAuth or no EKU)."""
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID

    cert = x509.load_pem_x509_certificate(cert_file.read_bytes())
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        names = [*map(str, san.get_values_for_type(x509.IPAddress)), *san.get_values_for_type(x509.DNSName)]
    except x509.ExtensionNotFound:
        names = []
    try:
        usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        server = ExtendedKeyUsageOID.SERVER_AUTH in usage
    except x509.ExtensionNotFound:
        server = True
    return names, server


def _names_host(names: list[str], host: str) -> bool:
    try:
        want = ipaddress.ip_address(host)
    except ValueError:
        return host.lower().rstrip(".") in {n.lower().rstrip(".") for n in names}
    for name in names:
        try:
            if ipaddress.ip_address(name) == want:
                return True
        except ValueError:
            continue
    return False


def _dialable(names: list[str]) -> list[str]:
    """The names a browser can open the page by: not pbrl's own ``<id>.<role>.pbrl``."""
    return [n for n in names if not n.lower().endswith(".pbrl")]


def _load_tls(cert: Path, key: Path, what: str) -> ssl.SSLContext:
    for path in (cert, key):
        if not path.is_file():
            raise ConfigError(f"{what}: {path} is missing")
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        context.load_cert_chain(cert, key)
    except (ssl.SSLError, OSError, ValueError) as exc:
        raise ConfigError(f"{what}: cannot load certificate {cert} with key {key}: {exc}") from None
    return context


def page_tls(cfg: LabelerConfig, certs: str, labeler_id: str) -> PageTLS | None:
    """The page's TLS, or None for plain HTTP; ConfigError where off loopback has no usable
    certificate and ``insecure_http`` is not set. ``certs``: the bus's certs folder ("" if none)."""
    host = cfg.host
    wildcard = host in _WILDCARDS
    if cfg.tls_cert:
        cert, key = Path(cfg.tls_cert), Path(cfg.tls_key)
        context = _load_tls(cert, key, "--tls-cert/--tls-key")
        try:
            names, _ = _cert_names(cert)
        except ValueError:   # a chain or a form cryptography does not read: the SAN is not checked
            names = []
        if not wildcard and not _names_host(names, host):
            log.warning("the page's certificate %s does not name %s (it names %s): browsers opening "
                        "https://%s/ will warn", cert, host, ", ".join(names) or "nothing", host)
        return PageTLS(context, cert, names)
    if is_loopback(host):
        return None
    address = "ADDRESS" if wildcard else host
    plain_http = ("--insecure-http serves it over plain HTTP instead, where anyone on the network "
                  "can read the token and the labels")
    if certs:
        from pbrl.security.certs import cert_paths

        cert, key = cert_paths(certs, "labeler", labeler_id)
        issue = f"pbrl certs issue {certs} --role labeler --id {labeler_id} --host {address}"
        if not (cert.exists() and key.exists()):
            problem = f"the labeler's certificate {cert} is missing"
        else:
            try:
                names, server = _cert_names(cert)
            except ValueError as exc:
                raise ConfigError(f"certs {certs}: cannot read {cert}: {exc}") from None
            if wildcard:
                covered = bool(_dialable(names))
                problem = (f"the labeler's certificate {cert} names no address the page can be "
                           f"opened at (it names {', '.join(names) or 'nothing'})")
            else:
                covered = _names_host(names, host)
                problem = (f"the labeler's certificate {cert} does not name {host} "
                           f"(it names {', '.join(names) or 'nothing'})")
            if covered and server:
                return PageTLS(_load_tls(cert, key, f"certs {certs}"), cert, names)
            if covered:
                problem = f"the labeler's certificate {cert} is not for serving TLS (no serverAuth)"
        advice = (f"issue one that names the address annotators open the page at with `{issue}` "
                  f"(and restart the labeler), or give one with --tls-cert FILE --tls-key FILE")
        if not cfg.insecure_http:
            raise ConfigError(f"the labeling page on {host} (off loopback) is served over HTTPS, but "
                              f"{problem}: {advice}; {plain_http}")
        log.warning("INSECURE: the labeling page on %s is served over PLAIN HTTP (--insecure-http): "
                    "anyone on the network can read the token and the labels; %s: %s",
                    host, problem, advice)
        return None
    if not cfg.insecure_http:
        raise ConfigError(
            f"the labeling page on {host} (off loopback) is served over HTTPS, and no certificate "
            f"is given: pass --tls-cert FILE --tls-key FILE, or the run's certificates with --certs "
            f"DIR, where the labeler's certificate names the host (`pbrl certs issue DIR --role "
            f"labeler --id {labeler_id} --host {address}`); {plain_http}")
    log.warning("INSECURE: the labeling page on %s is served over PLAIN HTTP (--insecure-http): anyone "
                "on the network can read the token and the labels; give it a certificate with "
                "--tls-cert FILE --tls-key FILE or --certs DIR", host)
    return None


def write_token_file(path: str | Path, token: str) -> Path:
    """Write ``token`` to ``path`` readable by its owner only: a new file created 0600 that
    replaces any old one (whose mode is not trusted); returns the absolute path."""
    path = Path(path).absolute()
    if path.is_dir():
        raise ConfigError(f"token_file {path} is a folder: name a file")
    try:
        mode = path.stat().st_mode & 0o777
    except FileNotFoundError:
        mode = None
    except OSError as exc:
        raise ConfigError(f"token_file {path}: {exc.strerror}") from None
    if mode is not None and mode & 0o077:
        log.warning("token file %s was readable by others (mode %03o): replaced by a 0600 one", path, mode)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    except OSError as exc:
        raise ConfigError(f"cannot write the token file {path}: {exc.strerror}; "
                          "set another one with --token-file FILE") from None
    try:
        with os.fdopen(fd, "w") as f:
            f.write(token + "\n")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


@dataclass
class Prepared:
    """A leased query with both clips rendered."""

    query: PreferenceQuery
    left: Clip
    right: Clip
    arrived_ns: int                  # wall clock when the pull returned it
    rendered_ns: int
    shown_at: float | None = None    # monotonic time of its first delivery to the page
    fetched: set = field(default_factory=set)  # the sides whose clip the page has fetched


@dataclass
class Annotator:
    name: str
    key: str
    labeler_id: str
    last_seen: float
    ready: deque = field(default_factory=deque)  # Prepared; ready[0] is on screen
    given: int = 0
    render_error: str = ""   # why the latest query meant for this page could not be shown; told once


class PageState:
    """The page's annotators, their prepared queries and the supplier thread that fills them."""

    def __init__(self, bus: Bus, cfg: LabelerConfig, base_id: str, stop: StopSignal):
        self.cfg = cfg
        self.base_id = base_id
        self.stop = stop
        self.queries = QueryDesk(bus)
        self.annotators: dict[str, Annotator] = {}   # by key
        self.cond = threading.Condition()
        self.render_errors = 0
        self._supplier = threading.Thread(target=self._supply, name="supplier", daemon=True)

    def start(self) -> None:
        self._supplier.start()

    def close(self) -> None:
        """Join the threads that call into zenoh before the bus closes (``stop`` is set)."""
        self._supplier.join(timeout=5.0)
        self.queries.close()

    def join(self, name: str, key: str | None) -> Annotator:
        if not _NAME.fullmatch(name or ""):
            raise ValueError("name must be 1-32 letters, digits, '-' or '_'")
        now = time.monotonic()
        with self.cond:
            if key and key in self.annotators and self.annotators[key].name == name:
                self.annotators[key].last_seen = now
                return self.annotators[key]
            for other in self.annotators.values():
                if other.name == name:
                    raise PermissionError(f"the name {name!r} is in use on another page: pick another")
            a = Annotator(name, secrets.token_urlsafe(16), f"{self.base_id}.{name}", now)
            self.annotators[a.key] = a
            self.cond.notify_all()
            return a

    def annotator(self, key: str) -> Annotator:
        with self.cond:
            a = self.annotators.get(key or "")
            if a is None:
                raise LookupError("unknown annotator key: join again with your name")
            a.last_seen = time.monotonic()
            return a

    def current(self, a: Annotator, wait_s: float) -> Prepared | None:
        """The query on the annotator's screen, waiting up to ``wait_s`` for one to be ready."""
        deadline = time.monotonic() + wait_s
        with self.cond:
            while True:
                while a.ready and a.ready[0].shown_at is None and \
                        a.ready[0].query.lease_expires_ns - time.time_ns() < _LEASE_MARGIN_NS:
                    a.ready.popleft()  # its lease runs out: the service gives it to someone else
                    self.cond.notify_all()
                if a.ready:
                    item = a.ready[0]
                    if item.shown_at is None:
                        item.shown_at = time.monotonic()
                    return item
                left = deadline - time.monotonic()
                if left <= 0 or self.stop.is_set():
                    return None
                self.cond.wait(min(left, 0.5))
                a.last_seen = time.monotonic()

    def answer(self, a: Annotator, query_id: str, choice: int) -> dict:
        with self.cond:
            if not a.ready or a.ready[0].query.query_id != query_id or a.ready[0].shown_at is None:
                raise LookupError(f"query {query_id!r} is not the one on your screen: reload the page")
            item = a.ready.popleft()
            self.cond.notify_all()
        self.queries.answer(a.labeler_id, "human", item.query, choice,
                            time.monotonic() - item.shown_at)
        ack = self.queries.wait_ack(a.labeler_id, query_id, self.cfg.ack_timeout_s)
        if ack is None:
            return {"accepted": None,
                    "reason": f"no answer from the reward service within {self.cfg.ack_timeout_s:g} s"}
        if ack.accepted and choice != Choice.SKIP:
            with self.cond:
                a.given += 1
        return {"accepted": ack.accepted, "reason": ack.reason}

    def progress(self, a: Annotator) -> dict:
        p = self.queries.progress
        return {"given": a.given, "labels_total": p.labels_total if p else None,
                "queue_length": p.queue_length if p else None,
                "budget_total": p.budget_total if p else None}

    def _needy(self) -> Annotator | None:
        """The active annotator with the fewest queries ready, if any has fewer than it should."""
        now = time.monotonic()
        with self.cond:
            for key in [k for k, a in self.annotators.items() if now - a.last_seen > self.cfg.idle_s]:
                log.info("annotator %s left (idle %.0f s)", self.annotators[key].name, self.cfg.idle_s)
                del self.annotators[key]  # its leases run out at the service
            # render ahead only once the page has the clips on screen: a render running while the
            # page switches to the next pair would slow that switch down (2 cores, one GIL)
            short = [a for a in self.annotators.values()
                     if not a.ready or (len(a.ready) < 1 + self.cfg.prefetch
                                        and len(a.ready[0].fetched) == 2)]
            return min(short, key=lambda a: len(a.ready)) if short else None

    def _supply(self) -> None:
        renderer = ClipRenderer(self.cfg.width, self.cfg.height, self.cfg.shadows,
                                self.cfg.reflections, self.cfg.jpeg_quality)
        try:
            while not self.stop.is_set():
                a = self._needy()
                if a is None:
                    with self.cond:
                        self.cond.wait(0.2)
                    continue
                query = self.queries.pull(a.labeler_id, self.cfg.human_lease_s, self.cfg.query_timeout_s)
                if query is None:
                    self.stop.wait(self.cfg.poll_s)
                    continue
                arrived = time.time_ns()
                try:
                    left = renderer.render(query.env_id, query.left)
                    right = renderer.render(query.env_id, query.right)
                except Exception as exc:  # one bad query must not end the supplier
                    self._decline(a, query, exc)
                    continue
                with self.cond:
                    if a.key in self.annotators:
                        a.ready.append(Prepared(query, left, right, arrived, time.time_ns()))
                        self.cond.notify_all()
        except BusClosed:
            pass
        finally:
            renderer.close()

    def _decline(self, a: Annotator, query: PreferenceQuery, exc: Exception) -> None:
        """Answer SKIP for a query that cannot be rendered, so the service moves it on, and tell
        the annotator's page why."""
        self.render_errors += 1
        log.warning("declining query %s: cannot render it: %s", query.query_id, exc,
                    exc_info=not isinstance(exc, ValueError))
        with self.cond:
            a.render_error = f"query {query.query_id} could not be shown (skipped): {exc}"
        self.queries.answer(a.labeler_id, "human", query, Choice.SKIP, 0.0)


class LabelingServer(ThreadingHTTPServer):
    """One thread per connection, at most MAX_HANDLERS of them."""

    daemon_threads = True

    def __init__(self, page: PageState, host: str, port: int, token: str,
                 tls: ssl.SSLContext | None = None):
        self.page = page
        self.token = token
        self.loopback = is_loopback(host)
        self.tls = tls
        self._handlers = threading.BoundedSemaphore(MAX_HANDLERS)
        super().__init__((host, port), Handler)
        if tls is not None:   # accept() hands out TLS sockets; each handshakes in its own thread
            self.socket = tls.wrap_socket(self.socket, server_side=True, do_handshake_on_connect=False)

    @property
    def port(self) -> int:
        return self.server_address[1]

    def process_request(self, request, client_address):
        if not self._handlers.acquire(blocking=False):
            self._refuse_busy(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._handlers.release()
            raise

    def process_request_thread(self, request, client_address):
        try:
            if self.tls is not None and not self._handshake(request, client_address):
                self.shutdown_request(request)
                return
            super().process_request_thread(request, client_address)
        finally:
            self._handlers.release()

    @staticmethod
    def _handshake(request, client_address) -> bool:
        try:
            request.settimeout(SOCKET_TIMEOUT_S)
            request.do_handshake()
            return True
        except (ssl.SSLError, OSError) as exc:   # plain HTTP, a stalled or an untrusting client
            log.debug("%s: TLS handshake failed: %s", client_address[0], exc)
            return False

    def _refuse_busy(self, request) -> None:
        body = json.dumps({"error": f"the labeler is serving {MAX_HANDLERS} connections: "
                                    "try again in a moment"}).encode()
        head = (f"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                f"Content-Length: {len(body)}\r\nRetry-After: 1\r\nConnection: close\r\n\r\n")
        try:
            request.settimeout(1.0)
            request.sendall(head.encode() + body)
        except OSError:
            pass
        self.shutdown_request(request)


class Handler(BaseHTTPRequestHandler):
    server: LabelingServer
    protocol_version = "HTTP/1.1"
    timeout = SOCKET_TIMEOUT_S   # on every read and write of the connection

    def log_message(self, fmt, *args):  # requests at debug level; never the token
        log.debug("%s %s", self.address_string(), fmt % args)

    # -- plumbing

    def _send(self, status: int, body: bytes, ctype: str, extra: dict | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _json(self, status: int, obj: dict) -> None:
        self._send(status, json.dumps(obj).encode(), "application/json")

    def _error(self, status: int, text: str) -> None:
        # a refused request's body may be unread: what follows it on the connection is no request
        self._send(status, json.dumps({"error": text}).encode(), "application/json",
                   {"Connection": "close"})

    def _allowed(self, api: bool) -> bool:
        """Host check against DNS rebinding on loopback; the token on every API request."""
        if self.server.loopback:
            host = (self.headers.get("Host") or "").rsplit(":", 1)[0].strip("[]")
            if not is_loopback(host):
                self._error(HTTPStatus.FORBIDDEN, f"Host {host!r} refused: open the page via 127.0.0.1")
                return False
        if api and self.server.token:
            given = self.headers.get("X-Pbrl-Token", "")
            if not given:
                self._error(HTTPStatus.UNAUTHORIZED, "token required: enter the labeler's token")
                return False
            if not hmac.compare_digest(given.encode(), self.server.token.encode()):
                self._error(HTTPStatus.FORBIDDEN, "wrong token")
                return False
        return True

    def _body(self) -> dict | None:
        if not (self.headers.get("Content-Type") or "").startswith("application/json"):
            self._error(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "send JSON (Content-Type: application/json)")
            return None
        length = (self.headers.get("Content-Length") or "").strip()
        if not _CONTENT_LENGTH.fullmatch(length):
            self._error(HTTPStatus.BAD_REQUEST, f"Content-Length {length!r} refused: send the "
                        "body's size in bytes, a non-negative number (no chunked bodies)")
            return None
        if len(length) > len(str(_MAX_BODY)) or int(length) > _MAX_BODY:
            self._error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                        f"request body of {length} bytes refused: at most {_MAX_BODY}")
            return None
        try:
            data = json.loads(self.rfile.read(int(length)) or b"{}")
            if not isinstance(data, dict):
                raise ValueError("not an object")
            return data
        except ValueError as exc:
            self._error(HTTPStatus.BAD_REQUEST, f"request body is not a small JSON object: {exc}")
            return None

    # -- routes

    def do_GET(self):
        url = urlsplit(self.path)
        params = {k: v[0] for k, v in parse_qs(url.query).items()}
        if url.path in _STATIC_FILES:
            if self._allowed(api=False):
                name, ctype = _STATIC_FILES[url.path]
                self._send(HTTPStatus.OK, (STATIC / name).read_bytes(), ctype,
                           {"Content-Security-Policy": "default-src 'self'; img-src 'self' blob:"})
            return
        if url.path == "/favicon.ico":
            self._send(HTTPStatus.NO_CONTENT, b"", "image/x-icon")
            return
        if not url.path.startswith("/api/"):
            self._error(HTTPStatus.NOT_FOUND, f"no such page {url.path}")
            return
        if not self._allowed(api=True):
            return
        page = self.server.page
        try:
            if url.path == "/api/status":
                self._json(HTTPStatus.OK, {"labeler": page.base_id, "prefetch": page.cfg.prefetch,
                                           "render_errors": page.render_errors,
                                           "instructions": page.cfg.instructions})
            elif url.path == "/api/next":
                a = page.annotator(params.get("key", ""))
                wait = min(max(float(params.get("wait", 0)), 0.0), _MAX_WAIT_S)
                item = page.current(a, wait)
                out = {"progress": page.progress(a)}
                with page.cond:
                    if a.render_error:
                        out["render_error"], a.render_error = a.render_error, ""
                if item is None:
                    out["waiting"] = True
                else:
                    out["query"] = {
                        "query_id": item.query.query_id, "env_id": item.query.env_id,
                        "arrived_ms": item.arrived_ns / 1e6, "rendered_ms": item.rendered_ns / 1e6,
                        "lease_expires_ns": item.query.lease_expires_ns,
                        "left": {"frames": item.left.frames, "fps": item.left.fps},
                        "right": {"frames": item.right.frames, "fps": item.right.fps},
                        "width": item.left.width, "height": item.left.height,
                    }
                self._json(HTTPStatus.OK, out)
            elif url.path == "/api/clip":
                a = page.annotator(params.get("key", ""))
                side = params.get("side")
                with page.cond:
                    item = next((p for p in a.ready if p.query.query_id == params.get("query")), None)
                if item is None or side not in ("left", "right"):
                    self._error(HTTPStatus.NOT_FOUND, "no such clip among your queries")
                else:
                    self._send(HTTPStatus.OK, getattr(item, side).jpeg, "image/jpeg")
                    with page.cond:
                        item.fetched.add(side)
                        page.cond.notify_all()
            else:
                self._error(HTTPStatus.NOT_FOUND, f"no such API {url.path}")
        except LookupError as exc:
            self._error(HTTPStatus.NOT_FOUND, str(exc.args[0]))
        except ValueError as exc:
            self._error(HTTPStatus.BAD_REQUEST, str(exc))

    def do_POST(self):
        url = urlsplit(self.path)
        if not url.path.startswith("/api/"):
            self._error(HTTPStatus.NOT_FOUND, f"no such API {url.path}")
            return
        if not self._allowed(api=True):
            return
        body = self._body()
        if body is None:
            return
        page = self.server.page
        try:
            if url.path == "/api/join":
                a = page.join(str(body.get("name", "")), body.get("key"))
                self._json(HTTPStatus.OK, {"key": a.key, "name": a.name, "labeler_id": a.labeler_id})
            elif url.path == "/api/label":
                a = page.annotator(str(body.get("key", "")))
                choice = _CHOICES.get(str(body.get("choice")))
                if choice is None:
                    raise ValueError(f"choice must be one of {', '.join(_CHOICES)}")
                result = page.answer(a, str(body.get("query_id", "")), choice)
                self._json(HTTPStatus.OK, {**result, "progress": page.progress(a)})
            else:
                self._error(HTTPStatus.NOT_FOUND, f"no such API {url.path}")
        except PermissionError as exc:
            self._error(HTTPStatus.CONFLICT, str(exc))
        except LookupError as exc:
            self._error(HTTPStatus.NOT_FOUND, str(exc.args[0]))
        except ValueError as exc:
            self._error(HTTPStatus.BAD_REQUEST, str(exc))


def _shown_host(host: str, tls: PageTLS | None) -> str:
    """The host of the printed URL: for a wildcard bind over TLS, a name its certificate carries
    (loopback first, as for plain HTTP)."""
    if tls is None or host not in _WILDCARDS:
        return host
    names = _dialable(tls.names)
    for loop in ("127.0.0.1", "localhost", "::1"):
        if _names_host(names, loop):
            return loop
    return names[0] if names else host


def serve(bus: Bus, cfg: LabelerConfig, labeler_id: str, stop: StopSignal) -> None:
    """Run the page until ``stop`` is set."""
    tls = page_tls(cfg, bus.cfg.certs, labeler_id)
    token = cfg.token
    if not is_loopback(cfg.host) and not token:
        token = secrets.token_urlsafe(18)
    page = PageState(bus, cfg, labeler_id, stop)
    try:
        server = LabelingServer(page, cfg.host, cfg.port, token, tls.context if tls else None)
    except OSError as exc:
        raise ConfigError(f"cannot serve the labeling page on {cfg.host}:{cfg.port}: {exc.strerror}; "
                          "pick another --port (0: any free one) or --host") from None
    try:
        token_file = write_token_file(cfg.token_file or default_token_file(labeler_id), token) \
            if token else None
    except BaseException:
        server.server_close()
        raise
    page.start()
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2},
                              name="http", daemon=True)
    thread.start()
    url = page_url(_shown_host(cfg.host, tls), server.port, tls is not None)
    print(f"labeling page on {url} (bound to {cfg.host}"
          + (f", certificate {tls.cert})" if tls else ")"), flush=True)
    if token_file is not None:
        print(f"token in {token_file} (mode 0600): the page asks for it", flush=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        with page.cond:
            page.cond.notify_all()
        server.shutdown()
        server.server_close()
        page.close()
