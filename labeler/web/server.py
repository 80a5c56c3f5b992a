"""The labeling page's HTTP server and the labeler's page loop: ``pbrl labeler --teacher human``.

Every connection gets its own handler thread, at most MAX_HANDLERS at once (the next one gets
503). Over TLS the handshake runs in that thread (with SOCKET_TIMEOUT_S), so a client that never
finishes it holds up no one else; a plain HTTP request to a TLS page gets its connection closed.
A connection that stalls for SOCKET_TIMEOUT_S is dropped. A request is dispatched by method and
path to its route (labeler.web.routes.ROUTES) once it passes its checks (labeler.web.security);
a body without a non-negative ``Content-Length`` of at most 4 KiB, or one that is not a JSON
object, is refused.
"""

from __future__ import annotations

import json
import logging
import re
import ssl
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlsplit

from pbrl.bus.session import Bus
from pbrl.config import ConfigError
from pbrl.process import StopSignal

from labeler.config import LabelerConfig, default_token_file, is_loopback, page_url
from labeler.web.annotators import PageState
from labeler.web.routes import ROUTES, Access
from labeler.web.security import page_tls, page_token, request_refusal, shown_host, write_token_file

log = logging.getLogger(__name__)

_CONTENT_LENGTH = re.compile(r"[0-9]+")
_MAX_BODY = 4096
SOCKET_TIMEOUT_S = 10.0   # a client that sends or reads nothing for this long is dropped
MAX_HANDLERS = 16         # connections handled at once; the next one gets 503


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
    """One connection's requests: each is checked, then answered by its route."""

    server: LabelingServer
    protocol_version = "HTTP/1.1"
    timeout = SOCKET_TIMEOUT_S   # on every read and write of the connection

    def log_message(self, fmt, *args):  # requests at debug level; never the token
        log.debug("%s %s", self.address_string(), fmt % args)

    def do_GET(self):
        self._dispatch("GET")

    def do_POST(self):
        self._dispatch("POST")

    # -- what routes answer with

    def reply(self, status: int, body: bytes, ctype: str, extra: dict | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def reply_json(self, status: int, obj: dict) -> None:
        self.reply(status, json.dumps(obj).encode(), "application/json")

    def refuse(self, status: int, text: str) -> None:
        # a refused request's body may be unread: what follows it on the connection is no request
        self.reply(status, json.dumps({"error": text}).encode(), "application/json",
                   {"Connection": "close"})

    # -- dispatch

    def _dispatch(self, method: str) -> None:
        url = urlsplit(self.path)
        route = ROUTES.get((method, url.path))
        if route is None and not url.path.startswith("/api/"):
            self.refuse(HTTPStatus.NOT_FOUND,
                        f"no such page {url.path}" if method == "GET" else f"no such API {url.path}")
            return
        access = route.access if route else Access.API   # an unknown API is refused the same way
        if access is not Access.OPEN:
            refusal = request_refusal(self.headers, self.server.loopback, self.server.token,
                                      api=access is Access.API)
            if refusal is not None:
                self.refuse(*refusal)
                return
        if method == "POST":
            args = self._body()
            if args is None:
                return
        else:
            args = {k: v[0] for k, v in parse_qs(url.query).items()}
        if route is None:
            self.refuse(HTTPStatus.NOT_FOUND, f"no such API {url.path}")
            return
        try:
            route.function(self, self.server.page, args)
        except PermissionError as exc:
            self.refuse(HTTPStatus.CONFLICT, str(exc))
        except LookupError as exc:
            self.refuse(HTTPStatus.NOT_FOUND, str(exc.args[0]))
        except ValueError as exc:
            self.refuse(HTTPStatus.BAD_REQUEST, str(exc))

    def _body(self) -> dict | None:
        """The request's JSON object, or None once it is refused."""
        if not (self.headers.get("Content-Type") or "").startswith("application/json"):
            self.refuse(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "send JSON (Content-Type: application/json)")
            return None
        length = (self.headers.get("Content-Length") or "").strip()
        if not _CONTENT_LENGTH.fullmatch(length):
            self.refuse(HTTPStatus.BAD_REQUEST, f"Content-Length {length!r} refused: send the "
                        "body's size in bytes, a non-negative number (no chunked bodies)")
            return None
        if len(length) > len(str(_MAX_BODY)) or int(length) > _MAX_BODY:
            self.refuse(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                        f"request body of {length} bytes refused: at most {_MAX_BODY}")
            return None
        try:
            data = json.loads(self.rfile.read(int(length)) or b"{}")
            if not isinstance(data, dict):
                raise ValueError("not an object")
            return data
        except ValueError as exc:
            self.refuse(HTTPStatus.BAD_REQUEST, f"request body is not a small JSON object: {exc}")
            return None


def serve(bus: Bus, cfg: LabelerConfig, labeler_id: str, stop: StopSignal) -> None:
    """Run the page until ``stop`` is set."""
    tls = page_tls(cfg, bus.cfg.certs, labeler_id)
    token = page_token(cfg)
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
    url = page_url(shown_host(cfg.host, tls), server.port, tls is not None)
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
