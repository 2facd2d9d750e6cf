"""The labelling page's web server: Starlette routes over a LabelSession, served by uvicorn.

Everything the page needs is served from here (no CDN: the page works on a robot's offline
laptop), and the Content-Security-Policy keeps the browser from fetching anything else. The
server holds a person's labels, so every request is checked before it reaches a route, also on
127.0.0.1 (another local user, or any web page the labeller has open, can reach that port):

- Host must name this server (127.0.0.1, localhost, [::1], or the --host address, with its port):
  a page whose domain was re-pointed to 127.0.0.1 (DNS rebinding) sends its own name and is refused.
- the session's random token: in the URL (`?token=`, what `arm label` prints) or the X-Arm-Token
  header on a read; on a write only in the header, which another site's form or link cannot set.
- a write's Origin, when sent, must be this server's, and a cross-site fetch (Sec-Fetch-Site) is refused.
- no websocket or other protocol upgrade: only plain HTTP is served.
- a body is read up to 1 MB (413 beyond, without reading the rest); malformed JSON, a list for an
  object or labels other than the JSON integers -1, 0, 1, null are a 400 with one line.
- a save names the revision it changes (If-Match, the ETag of the episode's GET); a stale one is a
  409 with the labels the file holds now, so another tab's or program's labels are not overwritten.
- the page (which holds the token) and every JSON reply are sent with Cache-Control: no-store.
Every refusal is one line in the reply and one in the log (logger arm_ros.labeler.refused).
"""
from __future__ import annotations

import json
import logging
import secrets
import socket
from collections.abc import Callable
from importlib import resources

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response
from starlette.routing import Route
from starlette.types import ASGIApp, Receive, Scope, Send

from arm_ros.core.errors import ArmError
from arm_ros.labeler.episodes import Conflict, LabelSession, episode_json, summary_json

log = logging.getLogger("arm_ros.labeler.refused")

STATIC = {"app.js": "text/javascript", "style.css": "text/css"}
HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; "
                               "connect-src 'self'; frame-ancestors 'none'",
    "Referrer-Policy": "no-referrer",  # the token is in the URL
    "X-Content-Type-Options": "nosniff",
}
NO_STORE = {**HEADERS, "Cache-Control": "no-store"}
LOOPBACK = frozenset({"127.0.0.1", "localhost", "[::1]"})
WILDCARDS = ("0.0.0.0", "::")
READS = ("GET", "HEAD")
MAX_BODY = 1024 * 1024


def _static(name: str) -> str:
    return resources.files("arm_ros.labeler").joinpath("static", name).read_text(encoding="utf-8")


def host_names(host: str) -> frozenset[str]:
    """The names a browser may send in Host for a server listening on `host`: the loopback names, the
    address itself, and for 0.0.0.0 / :: this machine's name and the addresses it resolves to."""
    names = set(LOOPBACK) | {_bracketed(host)}
    if host in WILDCARDS:
        machine = {socket.gethostname(), socket.getfqdn()}
        names |= machine
        for name in machine:
            try:
                names |= {_bracketed(str(info[4][0])) for info in socket.getaddrinfo(name, None)}
            except OSError:  # a name that does not resolve adds nothing
                continue
    return frozenset(n.lower() for n in names)


def _bracketed(address: str) -> str:
    return f"[{address}]" if ":" in address else address


class Guard:
    """ASGI middleware: the checks of the module docstring, before anything reaches a route."""

    def __init__(self, app: ASGIApp, token: str, names: frozenset[str]) -> None:
        self.app, self.token, self.names = app, token.encode(), names

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "lifespan":
            await self.app(scope, receive, send)
        elif scope["type"] == "websocket":  # closing before accepting: the server answers the handshake 403
            log.warning("refused a websocket connection to %s", scope.get("path"))
            await send({"type": "websocket.close", "code": 1008})
        elif scope["type"] != "http":
            raise ValueError(f"arm label serves http only, not {scope['type']!r}")
        else:
            request = Request(scope)
            why = self.refusal(request, scope.get("server"))
            if why is None:
                await self.app(scope, receive, send)
                return
            log.warning("refused %s %s: %s", request.method, request.url.path, why)
            await PlainTextResponse(f"arm label: {why}", 403, headers=NO_STORE)(scope, receive, send)

    def refusal(self, request: Request, server: tuple[str, int] | None) -> str | None:
        """Why the request is refused, or None."""
        host = request.headers.get("host", "")
        if server is None or not self._ours(host, server[1]):
            return f"Host {host!r} is not this server (a DNS rebinding page?); open the URL arm label printed"
        if "upgrade" in request.headers:
            return "no protocol upgrades (websocket) here, only HTTP"
        if request.method in READS:
            given = request.query_params.get("token") or request.headers.get("x-arm-token", "")
        else:
            origin = request.headers.get("origin")
            if origin is not None and not (origin.startswith("http://") and self._ours(origin[7:], server[1])):
                return f"a write from Origin {origin!r}, not this page"
            if request.headers.get("sec-fetch-site") == "cross-site":
                return "a cross-site write (Sec-Fetch-Site: cross-site)"
            if "token" in request.query_params:
                return "a write carries the token in the X-Arm-Token header, not in the URL"
            given = request.headers.get("x-arm-token", "")
        if not secrets.compare_digest(given.encode(), self.token):
            return "missing or wrong token (use the URL arm label printed)"
        return None

    def _ours(self, host: str, port: int) -> bool:
        """Is `host` (Host header form: name[:port]) one of our names with the port we listen on?"""
        name, sep, given = host.rpartition(":")
        if not sep or name.endswith(":") or (name.startswith("[") != name.endswith("]")):
            name, given = host, "80"  # no port: the browser's default
        return name.lower() in self.names and given == str(port)


class BadBody(Exception):
    """A request body that is too large (413) or not a JSON document (400)."""

    def __init__(self, status: int, why: str) -> None:
        super().__init__(why)
        self.status = status


async def read_json(request: Request) -> object:
    """The request's JSON body, read as it streams in and given up past MAX_BODY."""
    length = request.headers.get("content-length")
    if length is not None and not length.isdigit():
        raise BadBody(400, f"Content-Length {length!r} is not a number")
    if length is not None and int(length) > MAX_BODY:
        raise BadBody(413, f"a body of {length} bytes; at most 1 MB is read")
    data = bytearray()
    async for chunk in request.stream():
        data += chunk
        if len(data) > MAX_BODY:
            raise BadBody(413, "a body over 1 MB; at most 1 MB is read")
    try:
        return json.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise BadBody(400, "the body is not UTF-8 text") from None
    except RecursionError:
        raise BadBody(400, "the body is JSON nested too deeply") from None
    except ValueError as exc:
        raise BadBody(400, f"the body is not JSON ({exc})") from None


def _if_match(request: Request) -> str | None:
    """The revision named by If-Match ("abc", W/"abc" or abc), or None without the header."""
    value = request.headers.get("if-match")
    return None if value is None else value.strip().removeprefix("W/").strip('"')


def make_app(session: LabelSession, token: str, names: frozenset[str] = LOOPBACK) -> ASGIApp:
    """The page, its two static files and the JSON API, behind the Guard (Host one of `names`)."""

    def index(request: Request) -> Response:
        return HTMLResponse(_static("index.html").replace("__TOKEN__", token), headers=NO_STORE)

    def static(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in STATIC:
            return _text("not found", 404)
        return Response(_static(name), media_type=STATIC[name], headers=HEADERS)

    def episodes(request: Request) -> Response:
        return _json(summary_json(session))

    def episode(request: Request) -> Response:
        def detail() -> Response:
            body = episode_json(session, request.path_params["index"])
            return _json(body, body["etag"])
        return _failsafe(detail)

    def frame(request: Request) -> Response:
        p = request.path_params
        return _failsafe(lambda: Response(session.frame_png(p["index"], p["tick"], p["camera"]),
                                          media_type="image/png",
                                          headers={**HEADERS, "Cache-Control": "private, max-age=86400"}))

    routes = [Route("/", index), Route("/static/{name}", static), Route("/api/episodes", episodes),
              Route("/api/episodes/{index:int}", episode),
              Route("/api/episodes/{index:int}/frames/{tick:int}/{camera}.png", frame),
              Route("/api/episodes/{index:int}/labels", _saver(session), methods=["PUT"])]
    return Guard(Starlette(routes=routes), token, names)


def _saver(session: LabelSession) -> Callable:
    """PUT /api/episodes/{index}/labels: validate, check the revision, write; 400/404/409/413/500 say why."""

    async def save(request: Request) -> Response:
        index = request.path_params["index"]
        try:
            session.episode(index)
            body = await read_json(request)
            if not isinstance(body, dict):
                raise TypeError(f"expected a JSON object {{\"labels\": [...], \"success\": ...}}, "
                                f"not a {type(body).__name__}")
            saved, etag = await run_in_threadpool(session.save, index, body.get("labels"), body.get("success"),
                                                  _if_match(request))
        except KeyError:
            return _text("no such episode", 404)
        except BadBody as exc:
            return _refused(request, exc.status, f"not saved: {exc}")
        except (ValueError, TypeError) as exc:
            return _refused(request, 400, f"not saved: {exc}")
        except Conflict as exc:
            return _json({"error": str(exc), "labels": exc.labels, "success": exc.success, "etag": exc.etag},
                         exc.etag, 409)
        except (ArmError, OSError) as exc:
            return _refused(request, 500, f"not saved: {' '.join(str(exc).split())}")
        return _json({"saved": str(saved.dest), "labelled": saved.labelled(), "success": saved.success,
                      "etag": etag}, etag)

    return save


def _json(body: object, etag: str | None = None, status: int = 200) -> Response:
    return JSONResponse(body, status, headers={**NO_STORE, **({"ETag": f'"{etag}"'} if etag else {})})


def _text(text: str, status: int) -> Response:
    return PlainTextResponse(text, status, headers=NO_STORE)


def _refused(request: Request, status: int, why: str) -> Response:
    log.warning("%s %s: %d %s", request.method, request.url.path, status, why)
    return _text(why, status)


def _failsafe(fn: Callable[[], Response]) -> Response:
    """fn(), or 404 when it names an episode, tick or camera that does not exist, or 500 with one line
    when the labels file or the bag cannot be read."""
    try:
        return fn()
    except KeyError:
        return _text("not found", 404)
    except (ArmError, OSError) as exc:
        return _text(" ".join(str(exc).split()), 500)


def listen(host: str, port: int) -> socket.socket:
    """A listening socket (port 0: any free port), so the URL printed is the one really served."""
    try:
        sock = socket.create_server((host, port), family=socket.AF_INET6 if ":" in host else socket.AF_INET)
    except OSError as exc:
        raise ArmError(f"cannot listen on {host}:{port} ({exc.strerror or exc}); pick another --port or --host") \
            from None
    return sock


def url(sock: socket.socket, host: str, token: str | None) -> str:
    """The page's URL as printed (with the token) or as recorded in the lock file (token None: without)."""
    port = sock.getsockname()[1]
    shown = socket.gethostname() if host in WILDCARDS else _bracketed(host)
    return f"http://{shown}:{port}/" + (f"?token={token}" if token else "")


def serve(app: ASGIApp, sock: socket.socket) -> None:
    """Serve until Ctrl+C (uvicorn, quiet: errors only)."""
    import uvicorn

    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off"))
    server.run(sockets=[sock])
    if server.should_exit:
        # Stopped by a signal. uvicorn re-raises it once stopped, but inside asyncio's runner a re-raised
        # SIGINT only cancels the main task, and a test once saw the process exit 0 on Ctrl+C: end as a
        # terminal's Ctrl+C ends a program (`arm` turns this into exit status 130).
        raise KeyboardInterrupt
