"""Helpers of the labeller's tests: one HTTP request as the page (or an attacker) sends it, and `arm label`
run as a user runs it (LabelServer)."""
from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / "bags" / "episode_0901_drop"  # 14 ticks: 13 intervals
TOKEN = "test-token"


@dataclass
class Reply:
    status: int
    headers: dict[str, str]
    body: bytes

    def json(self) -> dict:
        return json.loads(self.body)


def call(address: str, method: str = "GET", body: object = None, *, token: str | None = TOKEN,
         headers: dict[str, str] | None = None, data: bytes | None = None, timeout: float = 30) -> Reply:
    """One request. The token goes where the page puts it: in the URL on a read, in X-Arm-Token on a write."""
    write = method not in ("GET", "HEAD")
    sent = {"Content-Type": "application/json", **({"X-Arm-Token": token} if write and token else {}),
            **(headers or {})}
    if token and not write:
        address += ("&" if "?" in address else "?") + f"token={token}"
    payload = data if data is not None else None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(address, method=method, data=payload, headers=sent)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return Reply(r.status, {k.lower(): v for k, v in r.headers.items()}, r.read())
    except urllib.error.HTTPError as e:
        return Reply(e.code, {k.lower(): v for k, v in e.headers.items()}, e.read())


def put_labels(base: str, index: int, labels: list, success: bool, etag: str | None, *,
               headers: dict[str, str] | None = None, **kw) -> Reply:
    """Save as the page does: with the revision it last saw in If-Match."""
    sent = {**({"If-Match": f'"{etag}"'} if etag is not None else {}), **(headers or {})}
    return call(f"{base}/api/episodes/{index}/labels", "PUT", {"labels": labels, "success": success},
                headers=sent, **kw)


class Served:
    """A command that serves `arm label`, started in its own session (as from a terminal); the URL is read
    from what it prints."""

    def __init__(self, argv: list[str], cwd: Path, env: dict[str, str] | None = None, timeout_s: float = 120) -> None:
        self.proc = subprocess.Popen(argv, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, start_new_session=True)
        self.timeout_s = timeout_s
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()
        self.url = self._wait_for_url()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put("")

    def _wait_for_url(self) -> str:
        while True:
            try:
                line = self.lines.get(timeout=self.timeout_s)
            except queue.Empty:
                raise AssertionError(f"arm label printed no URL in {self.timeout_s:g} s: {''.join(self.output)}") from None
            self.output.append(line)
            if not line:
                raise AssertionError(f"arm label exited ({self.proc.wait()}): {''.join(self.output)}")
            if line.startswith("open http://127.0.0.1:"):
                return line.split()[1]


class LabelServer(Served):
    """`arm label` as a user runs it, on a free port."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        super().__init__([sys.executable, "-m", "arm_ros.cli", "label", *args, "--port", "0"], cwd)

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=20)
