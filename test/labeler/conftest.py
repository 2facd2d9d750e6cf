"""Fixtures of the labeller's server tests: a bag copy, a real uvicorn server on a free port of 127.0.0.1,
and what that server logged."""
from __future__ import annotations

import logging
import shutil
import threading
from pathlib import Path

import pytest
from labelkit import BAG, TOKEN

from arm_ros.labeler.episodes import LabelSession
from arm_ros.labeler.server import listen, make_app, url


@pytest.fixture()
def bag(tmp_path: Path) -> Path:
    dest = tmp_path / "bags" / BAG.name
    shutil.copytree(BAG, dest)
    return dest


class ServerLog(logging.Handler):
    """What the server logged (uvicorn's errors with their tracebacks, the labeller's refusals)."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(self.format(record))

    @property
    def text(self) -> str:
        return "\n".join(self.lines)


@pytest.fixture()
def server_log():
    handler = ServerLog()
    handler.setFormatter(logging.Formatter("%(name)s %(levelname)s %(message)s"))
    loggers = [logging.getLogger(n) for n in ("uvicorn.error", "arm_ros.labeler")]
    for lg in loggers:
        lg.addHandler(handler)
    yield handler
    for lg in loggers:
        lg.removeHandler(handler)


@pytest.fixture()
def serve(server_log):
    """serve(session) -> base URL; the server stops at the end of the test. Its log goes to server_log
    (log_config=None: uvicorn leaves the loggers' handlers alone)."""
    import uvicorn

    servers = []

    def start(session: LabelSession) -> str:
        sock = listen("127.0.0.1", 0)
        config = uvicorn.Config(make_app(session, TOKEN), log_level="warning", lifespan="off", log_config=None)
        server = uvicorn.Server(config)
        thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
        thread.start()
        servers.append((server, thread))
        return url(sock, "127.0.0.1", TOKEN).split("/?")[0]

    yield start
    for server, thread in servers:
        server.should_exit = True
        thread.join(timeout=10)
