"""The labeling page's routes: one function per method and path, in ROUTES.

HTTP API (JSON; every /api request carries ``X-Pbrl-Token`` when a token is set):

    POST /api/join   {"name": "alice", "key": optional, to resume}  -> {"key", "labeler_id"}
    GET  /api/status                 -> {"labeler", "prefetch", "render_errors", "instructions"}
    GET  /api/next?key=K&wait=S      -> {"query": {...}} or {"waiting": true}; long-polls S seconds;
                                        "render_error" once when a query for K could not be shown
    GET  /api/clip?key=K&query=Q&side=left|right                     -> the clip's JPEG strip
    POST /api/label  {"key", "query_id", "choice": "left|right|equal|skip"} -> the service's ack

The page itself (``/``, ``/static/...``) holds no data and loads without the token, so that it can
ask for one. It shows the run's ``instructions`` above the clips (as text), the budget's progress
from the service's acks (labels_total / budget_total, queue length), and lets a person replay the
clips or slow them down (0.25x, 0.5x, 1x).

A route function answers through the Request's ``reply``/``reply_json``/``refuse``; what it raises
is answered by the server: LookupError 404, ValueError 400, PermissionError 409.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from http import HTTPStatus
from pathlib import Path
from typing import Protocol

from pbrl.bus.schema import Choice

from labeler.web.annotators import PageState

STATIC = Path(__file__).parent.parent / "static"
_CHOICES = {"left": Choice.LEFT, "right": Choice.RIGHT, "equal": Choice.EQUAL, "skip": Choice.SKIP}
_MAX_WAIT_S = 20.0
_PAGE_POLICY = {"Content-Security-Policy": "default-src 'self'; img-src 'self' blob:"}


class Request(Protocol):
    """What a route answers through (labeler.web.server.Handler)."""

    def reply(self, status: int, body: bytes, ctype: str, extra: dict | None = None) -> None: ...

    def reply_json(self, status: int, obj: dict) -> None: ...

    def refuse(self, status: int, text: str) -> None: ...


RouteFunction = Callable[[Request, PageState, dict], None]
"""(the request, the page, its arguments: the query string's for GET, the JSON body's for POST)"""


class Access(Enum):
    """The checks a request passes before its route runs (labeler.web.security.request_refusal)."""

    OPEN = "open"   # none
    PAGE = "page"   # the Host check: the page shell holds no data, and asks for the token
    API = "api"     # the Host check and the token


@dataclass(frozen=True)
class Route:
    function: RouteFunction
    access: Access


def _page_file(name: str, ctype: str) -> RouteFunction:
    def page_file(req: Request, page: PageState, args: dict) -> None:
        req.reply(HTTPStatus.OK, (STATIC / name).read_bytes(), ctype, _PAGE_POLICY)
    return page_file


def favicon(req: Request, page: PageState, args: dict) -> None:
    req.reply(HTTPStatus.NO_CONTENT, b"", "image/x-icon")


def status(req: Request, page: PageState, args: dict) -> None:
    req.reply_json(HTTPStatus.OK, {"labeler": page.base_id, "prefetch": page.cfg.prefetch,
                                   "render_errors": page.render_errors,
                                   "instructions": page.cfg.instructions})


def next_query(req: Request, page: PageState, args: dict) -> None:
    """The query on the annotator's screen, long-polling ``wait`` seconds for one."""
    a = page.annotator(args.get("key", ""))
    wait = min(max(float(args.get("wait", 0)), 0.0), _MAX_WAIT_S)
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
    req.reply_json(HTTPStatus.OK, out)


def clip(req: Request, page: PageState, args: dict) -> None:
    """One side's JPEG strip of a query the annotator holds; marked fetched once it is sent."""
    a = page.annotator(args.get("key", ""))
    side = args.get("side")
    with page.cond:
        item = next((p for p in a.ready if p.query.query_id == args.get("query")), None)
    if item is None or side not in ("left", "right"):
        req.refuse(HTTPStatus.NOT_FOUND, "no such clip among your queries")
        return
    req.reply(HTTPStatus.OK, getattr(item, side).jpeg, "image/jpeg")
    with page.cond:
        item.fetched.add(side)
        page.cond.notify_all()


def join(req: Request, page: PageState, args: dict) -> None:
    a = page.join(str(args.get("name", "")), args.get("key"))
    req.reply_json(HTTPStatus.OK, {"key": a.key, "name": a.name, "labeler_id": a.labeler_id})


def label(req: Request, page: PageState, args: dict) -> None:
    a = page.annotator(str(args.get("key", "")))
    choice = _CHOICES.get(str(args.get("choice")))
    if choice is None:
        raise ValueError(f"choice must be one of {', '.join(_CHOICES)}")
    result = page.answer(a, str(args.get("query_id", "")), choice)
    req.reply_json(HTTPStatus.OK, {**result, "progress": page.progress(a)})


ROUTES: dict[tuple[str, str], Route] = {
    ("GET", "/"): Route(_page_file("index.html", "text/html; charset=utf-8"), Access.PAGE),
    ("GET", "/static/page.js"): Route(_page_file("page.js", "text/javascript; charset=utf-8"), Access.PAGE),
    ("GET", "/static/page.css"): Route(_page_file("page.css", "text/css; charset=utf-8"), Access.PAGE),
    ("GET", "/favicon.ico"): Route(favicon, Access.OPEN),
    ("GET", "/api/status"): Route(status, Access.API),
    ("GET", "/api/next"): Route(next_query, Access.API),
    ("GET", "/api/clip"): Route(clip, Access.API),
    ("POST", "/api/join"): Route(join, Access.API),
    ("POST", "/api/label"): Route(label, Access.API),
}
