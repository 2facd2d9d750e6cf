"""What `arm label`'s server refuses, found by a security probe: a foreign Host (DNS rebinding), a foreign
Origin or a cross-site fetch on a write, a token in a write's URL, bodies over 1 MB, malformed bodies and
labels that are not exactly -1, 0, 1 or null, websocket upgrades, cached tokens, lost updates (ETag and
If-Match), and a save queued behind a slow frame decode.

A real uvicorn server on a free port of 127.0.0.1 over copies of a sample bag; requests by urllib, or by
a raw socket where urllib cannot send what an attacker would.
"""
from __future__ import annotations

import asyncio
import hashlib
import json
import os
import shutil
import socket
import threading
from pathlib import Path

import pytest
from labelkit import BAG, TOKEN, Reply, call, put_labels

from arm_ros.core.labels import write_labels
from arm_ros.core.sampling import Sampling
from arm_ros.labeler.episodes import STEPS_IN_MEMORY, LabelSession, labels_dest
from arm_ros.labeler.server import LOOPBACK, host_names, make_app
from arm_ros.testing.synthetic import SyntheticSpec, write_synthetic

LABELS = "/api/episodes/0/labels"


@pytest.fixture()
def base(trossen, bag, serve) -> str:
    return serve(LabelSession.open([bag], trossen, Sampling()))


def _port(base: str) -> int:
    return int(base.rsplit(":", 1)[1])


def _one_line(reply: Reply) -> str:
    text = reply.body.decode()
    assert len(text.strip().splitlines()) == 1, text
    return text


def _raw(base: str, head: str, body: bytes = b"", timeout: float = 30) -> tuple[int, str]:
    """Send a request as bytes (headers urllib will not send) and read the status line and body."""
    with socket.create_connection(("127.0.0.1", _port(base)), timeout=timeout) as s:
        s.sendall(head.replace("\n", "\r\n").encode() + b"\r\n" + body)
        reply = b""
        while b"\r\n\r\n" not in reply or len(reply.split(b"\r\n\r\n", 1)[1]) < _length(reply):
            chunk = s.recv(65536)
            if not chunk:
                break
            reply += chunk
    status_line, _, rest = reply.partition(b"\r\n")
    return int(status_line.split()[1]), rest.split(b"\r\n\r\n", 1)[1].decode()


def _length(reply: bytes) -> int:
    for line in reply.split(b"\r\n\r\n", 1)[0].split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            return int(value)
    return 0


def test_host_must_be_this_server(base, server_log):
    """DNS rebinding: a page at evil.example whose name now points to 127.0.0.1 sends Host: evil.example."""
    port = _port(base)
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}"):
        assert call(base + "/api/episodes", headers={"Host": host}).status == 200, host
    for host in (f"evil.example:{port}", f"127.0.0.1:{port + 1}", "127.0.0.1", f"127.0.0.1.evil.example:{port}"):
        reply = call(base + "/api/episodes", headers={"Host": host})
        assert reply.status == 403 and "Host" in _one_line(reply), (host, reply)
    assert server_log.text.count(f"'evil.example:{port}'") == 1  # the refusal is logged, once, on one line


def test_host_names_follow_the_listening_address():
    """What `arm label --host` lets browsers call it: the loopback names always, the address given, and
    for 0.0.0.0 this machine's name (what the printed URL shows)."""
    assert host_names("127.0.0.1") == LOOPBACK
    assert host_names("::1") == LOOPBACK
    assert host_names("192.0.2.7") == LOOPBACK | {"192.0.2.7"}
    assert host_names("fe80::1") == LOOPBACK | {"[fe80::1]"}
    assert {socket.gethostname().lower(), *LOOPBACK} <= host_names("0.0.0.0")


def test_writes_need_this_origin_and_the_token_in_a_header(base):
    port = _port(base)
    own = {"Origin": f"http://127.0.0.1:{port}"}
    assert put_labels(base, 0, [None] * 13, False, "absent", headers=own).status == 200
    etag = call(base + "/api/episodes/0").json()["etag"]
    for foreign in ({"Origin": "http://evil.example"}, {"Origin": "null"}, {"Origin": f"https://127.0.0.1:{port}"},
                    {"Sec-Fetch-Site": "cross-site"}):
        reply = put_labels(base, 0, [1] * 13, True, etag, headers=foreign)
        assert reply.status == 403 and _one_line(reply), (foreign, reply)
    in_url = call(base + LABELS + f"?token={TOKEN}", "PUT", {"labels": [1] * 13, "success": True}, token=None,
                  headers={"If-Match": f'"{etag}"'})
    assert in_url.status == 403 and "X-Arm-Token" in _one_line(in_url)
    both = call(base + LABELS + f"?token={TOKEN}", "PUT", {"labels": [1] * 13, "success": True},
                headers={"If-Match": f'"{etag}"'})
    assert both.status == 403
    assert put_labels(base, 0, [1] * 13, True, etag, token="wrong").status == 403
    assert call(base + "/api/episodes/0").json()["labels"] == [None] * 13  # nothing above was saved


def test_bodies_over_a_megabyte_are_refused_unread(base, bag):
    port = _port(base)
    head = (f"PUT {LABELS} HTTP/1.1\nHost: 127.0.0.1:{port}\nX-Arm-Token: {TOKEN}\nIf-Match: \"absent\"\n"
            "Content-Type: application/json\n")
    # announced: refused before a byte of the body is sent
    status, text = _raw(base, head + f"Content-Length: {2 * 1024 * 1024}\n")
    assert status == 413 and "1 MB" in text
    # chunked, never finished: refused once 1 MB has arrived, not after reading it all
    chunk = b"[" * 65536
    body = b"".join(b"%x\r\n%s\r\n" % (len(chunk), chunk) for _ in range(24))  # 1.5 MB, no final chunk
    status, text = _raw(base, head + "Transfer-Encoding: chunked\n", body)
    assert status == 413 and "1 MB" in text
    assert not labels_dest(bag).exists()


@pytest.mark.parametrize(("body", "why"), [
    (b"[" * 100_000, "JSON"), (b"[1, 2]", "object"), (b'{"labels": "\xff\xfe"}', "UTF-8"), (b"labels=1", "JSON"),
    (b'{"labels": [1.0' + b", null" * 12 + b'], "success": true}', "-1, 0, 1 or null"),
    (b'{"labels": [-0.0' + b", null" * 12 + b'], "success": true}', "-1, 0, 1 or null"),
    (b'{"labels": [true' + b", null" * 12 + b'], "success": true}', "-1, 0, 1 or null"),
    (b'{"labels": [1' + b", null" * 12 + b'], "success": 1}', "success"),
])
def test_malformed_bodies_are_one_line_400s(base, bag, server_log, body, why):
    reply = call(base + LABELS, "PUT", data=body, headers={"If-Match": '"absent"'})
    assert reply.status == 400 and why in _one_line(reply), reply
    assert "attribute" not in reply.body.decode()
    assert "Traceback" not in server_log.text and "Exception" not in server_log.text, server_log.text
    assert not labels_dest(bag).exists()


def test_websocket_upgrades_are_refused(base, trossen, bag):
    """No websocket library is installed here (uvicorn then hands the upgrade to the app as plain HTTP):
    the raw handshake below gets 403 either way, and the app refuses a websocket scope before accepting
    it, which uvicorn turns into a 403 when `websockets` or `wsproto` is installed."""
    port = _port(base)
    status, _ = _raw(base, f"GET /?token={TOKEN} HTTP/1.1\nHost: 127.0.0.1:{port}\nUpgrade: websocket\n"
                           "Connection: Upgrade\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\n"
                           "Sec-WebSocket-Version: 13\n")
    assert status == 403
    app = make_app(LabelSession.open([bag], trossen, Sampling()), TOKEN)
    sent: list[dict] = []

    async def receive() -> dict:
        return {"type": "websocket.connect"}

    async def send(message: dict) -> None:
        sent.append(message)

    scope = {"type": "websocket", "path": "/", "query_string": f"token={TOKEN}".encode(), "server": ("127.0.0.1", port),
             "headers": [(b"host", f"127.0.0.1:{port}".encode())], "scheme": "ws", "subprotocols": []}
    asyncio.run(app(scope, receive, send))
    assert [m["type"] for m in sent] == ["websocket.close"]
    with pytest.raises(ValueError, match="http only"):
        asyncio.run(app({"type": "webtransport"}, receive, send))


def test_the_page_and_json_are_not_cached(base):
    for path in ("/", "/api/episodes", "/api/episodes/0"):
        assert call(base + path).headers["cache-control"] == "no-store", path
    assert put_labels(base, 0, [None] * 13, True, "absent").headers["cache-control"] == "no-store"
    assert call(base + "/api/episodes/7").headers["cache-control"] == "no-store"


def test_a_stale_revision_is_a_409_with_the_current_labels(base, bag):
    dest = labels_dest(bag)
    detail = call(base + "/api/episodes/0")
    assert detail.json()["etag"] == "absent" and detail.headers["etag"] == '"absent"'
    mine = [1] + [None] * 12
    missing = put_labels(base, 0, mine, False, None)
    assert missing.status == 409 and missing.json()["etag"] == "absent" and missing.json()["labels"] == [None] * 13
    saved = put_labels(base, 0, mine, False, "absent")
    etag = saved.json()["etag"]
    assert saved.status == 200 and etag == hashlib.sha256(dest.read_bytes()).hexdigest()
    assert saved.headers["etag"] == f'"{etag}"'
    stale = put_labels(base, 0, [0] * 13, True, "absent")
    assert stale.status == 409 and stale.json()["labels"] == mine and stale.json()["etag"] == etag
    # another program rewrites the file: the page's revision is stale, and GET shows the other's labels
    theirs = [None] * 12 + [-1]
    tick_ns = json.loads(dest.read_text())["tick_ns"]
    write_labels(dest, BAG.name, tick_ns, theirs, True, "human")
    conflict = put_labels(base, 0, [0] * 13, False, etag)
    assert conflict.status == 409 and conflict.json() == {
        "error": conflict.json()["error"], "labels": theirs, "success": True,
        "etag": hashlib.sha256(dest.read_bytes()).hexdigest()}
    assert "changed" in conflict.json()["error"]
    fresh = call(base + "/api/episodes/0").json()
    assert fresh["labels"] == theirs and fresh["etag"] == conflict.json()["etag"]
    assert put_labels(base, 0, [0] * 13, False, fresh["etag"]).status == 200


def _open_in_this_process(path: Path) -> bool:
    """Is `path` open in this process (a decode reading the bag)?"""
    fds = Path("/proc/self/fd")
    for fd in fds.iterdir():
        try:
            if os.readlink(fd) == str(path):
                return True
        except OSError:  # closed meanwhile
            continue
    return False


def test_a_save_does_not_wait_for_a_frame_decode(trossen, bag, serve, tmp_path):
    """A long bag evicted from memory (STEPS_IN_MEMORY others opened after it, no step cache) is decoded
    again for a frame request, for seconds; a save of another episode meanwhile completes at once."""
    long_bag = write_synthetic(tmp_path / "long", trossen, SyntheticSpec(duration_s=600, camera_hz=2, joint_hz=10))
    copies = [bag]
    for k in range(1, STEPS_IN_MEMORY):
        copies.append(shutil.copytree(bag, tmp_path / f"copy{k}" / bag.name))
    base = serve(LabelSession.open([long_bag, *copies], trossen, Sampling()))
    mcap = next(long_bag.glob("*.mcap")).resolve()
    frame: list[int] = []
    reader = threading.Thread(target=lambda: frame.append(call(base + "/api/episodes/0/frames/300/high.png").status))
    reader.start()
    while not _open_in_this_process(mcap):  # the decode has started (the frame request holds the bag open)
        assert reader.is_alive(), frame
        threading.Event().wait(0.005)
    saved = put_labels(base, 1, [1] * 13, True, "absent", timeout=60)
    still_decoding = _open_in_this_process(mcap)
    reader.join(timeout=120)
    assert saved.status == 200 and still_decoding, "the save waited for the frame decode"
    assert frame == [200]
