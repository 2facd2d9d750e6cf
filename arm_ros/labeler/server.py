"""The labelling page's web server: Starlette routes over a LabelSession, served by uvicorn.

Everything the page needs is served from here (no CDN: the page works on a robot's offline
laptop), and the Content-Security-Policy keeps the browser from fetching anything else. Every
request must carry the session's random token (`?token=` or an `X-Arm-Token` header), also on
127.0.0.1: another local user, or a web page doing DNS rebinding, must not read or write labels.
"""
from __future__ import annotations

import json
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
from arm_ros.labeler.episodes import LabelSession, episode_json, summary_json

STATIC = {"app.js": "text/javascript", "style.css": "text/css"}
HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; "
                               "connect-src 'self'; frame-ancestors 'none'",
    "Referrer-Policy": "no-referrer",  # the token is in the URL
    "X-Content-Type-Options": "nosniff",
}


def _static(name: str) -> str:
    return resources.files("arm_ros.labeler").joinpath("static", name).read_text(encoding="utf-8")


class TokenGuard:
    """ASGI middleware: a request without the session's token gets 403 and reaches nothing."""

    def __init__(self, app: ASGIApp, token: str) -> None:
        self.app, self.token = app, token.encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            request = Request(scope)
            given = request.query_params.get("token") or request.headers.get("x-arm-token", "")
            if not secrets.compare_digest(given.encode(), self.token):
                await PlainTextResponse("arm label: missing or wrong token (use the URL arm label printed)",
                                        403, headers=HEADERS)(scope, receive, send)
                return
        await self.app(scope, receive, send)


def make_app(session: LabelSession, token: str) -> ASGIApp:
    """The page, its two static files and the JSON API, behind the token."""

    def index(request: Request) -> Response:
        return HTMLResponse(_static("index.html").replace("__TOKEN__", token), headers=HEADERS)

    def static(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in STATIC:
            return PlainTextResponse("not found", 404, headers=HEADERS)
        return Response(_static(name), media_type=STATIC[name], headers=HEADERS)

    def episodes(request: Request) -> Response:
        return _json(summary_json(session))

    def episode(request: Request) -> Response:
        return _lookup(lambda: _json(episode_json(session, request.path_params["index"])))

    def frame(request: Request) -> Response:
        p = request.path_params
        return _lookup(lambda: Response(session.frame_png(p["index"], p["tick"], p["camera"]), media_type="image/png",
                                        headers={**HEADERS, "Cache-Control": "private, max-age=86400"}))

    async def save(request: Request) -> Response:
        try:
            body = json.loads(await request.body())
            index = request.path_params["index"]
            session.episode(index)
            saved = await run_in_threadpool(session.save, index, body.get("labels"), body.get("success"))
        except KeyError:
            return PlainTextResponse("no such episode", 404, headers=HEADERS)
        except (ValueError, TypeError, AttributeError) as exc:
            return PlainTextResponse(f"not saved: {exc}", 400, headers=HEADERS)
        except (ArmError, OSError) as exc:
            return PlainTextResponse(f"not saved: {exc}", 500, headers=HEADERS)
        return _json({"saved": str(saved.dest), "labelled": saved.labelled(), "success": saved.success})

    routes = [Route("/", index), Route("/static/{name}", static), Route("/api/episodes", episodes),
              Route("/api/episodes/{index:int}", episode),
              Route("/api/episodes/{index:int}/frames/{tick:int}/{camera}.png", frame),
              Route("/api/episodes/{index:int}/labels", save, methods=["PUT"])]
    return TokenGuard(Starlette(routes=routes), token)


def _json(body: object) -> Response:
    return JSONResponse(body, headers={**HEADERS, "Cache-Control": "no-store"})


def _lookup(fn: Callable[[], Response]) -> Response:
    """fn(), or 404 when it names an episode, tick or camera that does not exist."""
    try:
        return fn()
    except KeyError:
        return PlainTextResponse("not found", 404, headers=HEADERS)


def listen(host: str, port: int) -> socket.socket:
    """A listening socket (port 0: any free port), so the URL printed is the one really served."""
    try:
        sock = socket.create_server((host, port), family=socket.AF_INET6 if ":" in host else socket.AF_INET)
    except OSError as exc:
        raise ArmError(f"cannot listen on {host}:{port} ({exc.strerror or exc}); pick another --port or --host") \
            from None
    return sock


def url(sock: socket.socket, host: str, token: str) -> str:
    port = sock.getsockname()[1]
    shown = socket.gethostname() if host in ("0.0.0.0", "::") else f"[{host}]" if ":" in host else host
    return f"http://{shown}:{port}/?token={token}"


def serve(app: ASGIApp, sock: socket.socket) -> None:
    """Serve until Ctrl+C (uvicorn, quiet: errors only)."""
    import uvicorn

    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off"))
    server.run(sockets=[sock])
