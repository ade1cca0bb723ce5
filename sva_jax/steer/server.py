"""HTTP side of the steering page: routing and request validation over a :class:`SteerService`.

Endpoints (all JSON unless noted)::

    GET  /                         the page (static/index.html); /static/NAME its scripts and styles
    GET  /api/info                 policy, suite, image size, tasks
    GET  /api/frame?task=T&seed=K  first agentview frame (PNG data URL) and the gripper's pixel
    POST /api/run                  a trace document (the evaluator's --traces format) with exactly one
                                   trace, plus optional "max_steps"; -> 202 {"job", "position", ...}
    GET  /api/job/ID               queued (position) | running (phase, elapsed_s) | done (result) | error

Every bad request gets a 4xx ``{"error": message}`` naming the field, and the
server goes on serving. :func:`handle` is plain Python (method, path, headers,
body reader -> status, content type, bytes), so it is testable without sockets.
"""

from __future__ import annotations

import json
import os
import re
import sys
import threading
import urllib.parse
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Callable

from sva_jax.eval.episodes import EvalInputError, parse_trace_json
from sva_jax.steer.service import QueueFull, SteerService

STATIC_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "static")
STATIC_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                ".css": "text/css; charset=utf-8", ".png": "image/png", ".svg": "image/svg+xml"}
_STATIC_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")
_JOB_PATH = re.compile(r"^/api/job/([0-9a-f]{1,32})$")

Response = tuple[int, str, bytes]


class ApiError(Exception):
    """A request the server refuses: HTTP status + a message that names the field."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


def _json(status: int, obj: Any) -> Response:
    return status, "application/json", json.dumps(obj, allow_nan=False).encode()


def _static(name: str) -> Response:
    ext = os.path.splitext(name)[1]
    path = os.path.join(STATIC_DIR, name)
    if not _STATIC_NAME.match(name) or ext not in STATIC_TYPES or not os.path.isfile(path):
        raise ApiError(404, f"no such file {name!r}")
    with open(path, "rb") as f:
        return 200, STATIC_TYPES[ext], f.read()


def _query_int(query: dict, name: str, default: int) -> int:
    values = query.get(name)
    if not values:
        return default
    try:
        value = int(values[0])
    except ValueError:
        raise ApiError(400, f"{name} must be a non-negative integer, got {values[0]!r}") from None
    if value < 0:
        raise ApiError(400, f"{name} must be a non-negative integer, got {value}")
    return value


def read_json_body(headers: Any, read: Callable[[int], bytes], max_bytes: int) -> Any:
    """The request's JSON body; refuses a wrong content type (415), a missing / too large length, bad JSON."""
    ctype = (headers.get("Content-Type") or "").split(";")[0].strip().lower()
    if ctype != "application/json":
        raise ApiError(415, f"Content-Type must be application/json, got {ctype or 'none'!r}")
    length = headers.get("Content-Length")
    try:
        n = int(length)
    except (TypeError, ValueError):
        raise ApiError(411, "Content-Length header is required (an integer)") from None
    if n < 0:
        raise ApiError(400, f"Content-Length must be >= 0, got {n}")
    if n > max_bytes:
        raise ApiError(413, f"request body is {n} bytes; at most {max_bytes} are accepted")
    raw = read(n)
    try:
        # NaN / Infinity literals parse, so the trace parser reports them with the field that holds them.
        return json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as err:
        raise ApiError(400, f"body is not valid JSON ({err})") from None


def parse_run_request(service: SteerService, body: Any):
    """(episode, max_steps) of a POST /api/run body; the trace document is parsed by the evaluator's own parser."""
    if not isinstance(body, dict):
        raise ApiError(400, 'body must be a JSON object {"image_size": [H, W], "traces": [{task, seed, points}]}')
    body = dict(body)
    max_steps = body.pop("max_steps", None)
    if max_steps is not None and (not isinstance(max_steps, int) or isinstance(max_steps, bool) or max_steps < 1):
        raise ApiError(400, f"max_steps must be a positive integer, got {max_steps!r}")
    unknown = sorted(set(body) - {"image_size", "traces"})
    if unknown:
        raise ApiError(400, f"unknown field(s) {unknown}; expected image_size, traces and optionally max_steps")
    if isinstance(body.get("traces"), list) and len(body["traces"]) > 1:
        raise ApiError(400, f"traces must hold exactly one trace per run, got {len(body['traces'])}")
    try:
        episodes = parse_trace_json(body, service.tasks, service.image_hw, "request")
    except EvalInputError as err:
        raise ApiError(400, str(err)) from None
    return episodes[0], max_steps


def handle(service: SteerService, method: str, target: str, headers: Any, read: Callable[[int], bytes]) -> Response:
    """Route one request; any :class:`ApiError` becomes its status with ``{"error": message}``."""
    try:
        return _route(service, method, target, headers, read)
    except ApiError as err:
        return _json(err.status, {"error": err.message})


def _route(service: SteerService, method: str, target: str, headers: Any, read) -> Response:
    url = urllib.parse.urlsplit(target)
    path, query = url.path, urllib.parse.parse_qs(url.query)
    if method == "GET":
        if path in ("/", "/index.html"):
            return _static("index.html")
        if path.startswith("/static/"):
            return _static(path[len("/static/"):])
        if path == "/api/info":
            return _json(200, service.info())
        if path == "/api/frame":
            task = (query.get("task") or [""])[0]
            if task not in service.by_name:
                raise ApiError(400, f"task: unknown task {task!r}; suite {service.suite!r} has "
                                    f"{sorted(service.by_name)}")
            return _json(200, service.first_frame(task, _query_int(query, "seed", 0)))
        match = _JOB_PATH.match(path)
        if match:
            job = service.job(match.group(1))
            if job is None:
                raise ApiError(404, f"no job {match.group(1)!r} (finished jobs are kept for a while only)")
            return _json(200, job)
        if path == "/api/run":
            raise ApiError(405, "POST a trace document to /api/run")
        raise ApiError(404, f"no such page {path!r}")
    if method == "POST":
        if path != "/api/run":
            raise ApiError(404 if not path.startswith("/api/") else 405, f"cannot POST to {path!r}")
        body = read_json_body(headers, read, service.cfg.max_body_bytes)
        episode, max_steps = parse_run_request(service, body)
        try:
            return _json(202, service.submit(episode, max_steps))
        except QueueFull as err:
            raise ApiError(503, str(err)) from None
    raise ApiError(405, f"method {method} is not supported")


class Handler(BaseHTTPRequestHandler):
    """Adapter from :mod:`http.server` to :func:`handle`; the service is the server's ``service``."""

    server_version = "sva-steer/0.1"
    protocol_version = "HTTP/1.1"

    def _respond(self, method: str) -> None:
        service: SteerService = self.server.service  # type: ignore[attr-defined]
        try:
            status, ctype, data = handle(service, method, self.path, self.headers, self.rfile.read)
        except Exception as err:  # a bug in one request must not stop the server
            status, ctype, data = _json(500, {"error": f"{type(err).__name__}: {err}"})
        if method != "GET" and status >= 400:
            self.close_connection = True  # a refused body may be unread: it must not be taken for the next request
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        if method != "HEAD":
            self.wfile.write(data)

    def do_GET(self) -> None:  # noqa: N802 (http.server naming)
        self._respond("GET")

    def do_POST(self) -> None:  # noqa: N802
        self._respond("POST")

    def do_PUT(self) -> None:  # noqa: N802
        self._respond("PUT")

    def do_DELETE(self) -> None:  # noqa: N802
        self._respond("DELETE")

    def log_message(self, fmt: str, *args) -> None:
        if self.server.verbose:  # type: ignore[attr-defined]
            sys.stderr.write(f"{self.address_string()} - {fmt % args}\n")


def make_server(service: SteerService, verbose: bool = False) -> ThreadingHTTPServer:
    """A bound (not yet serving) ThreadingHTTPServer for ``service`` at ``service.cfg.host:port``."""
    server = ThreadingHTTPServer((service.cfg.host, service.cfg.port), Handler)
    server.daemon_threads = True
    server.service = service  # type: ignore[attr-defined]
    server.verbose = verbose  # type: ignore[attr-defined]
    return server


def serve_in_thread(service: SteerService, verbose: bool = False) -> tuple[ThreadingHTTPServer, threading.Thread]:
    """Start the service's worker and an HTTP server in a daemon thread (tests, notebooks)."""
    service.start()
    server = make_server(service, verbose)
    thread = threading.Thread(target=server.serve_forever, name="steer-http", daemon=True)
    thread.start()
    return server, thread
