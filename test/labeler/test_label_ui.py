"""`arm label` in a real headless Chromium: an episode labelled by keystrokes is saved as typed, and a
reload shows the same state; a save refused because another tab saved meanwhile (409) opens the
conflict dialog, and merge (by key) or overwrite (by click) end in the file as chosen; with a model the
episodes come in `arm queue`'s order, each opens at its most uncertain interval, `a` accepts every
interval the model is sure of and `j` jumps to the most uncertain one left. The server is the real CLI
in a subprocess, over sample bag copies.

Needs Debian's chromium + chromium-driver; skipped (with the reason) only outside CI: under CI=true a
missing browser fails the test, so the CI run cannot pass without it.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import pytest

from labelkit import LabelServer, call, put_labels

from arm_ros.core.labels import labels_path, load_labels

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / "bags" / "episode_0901_drop"  # 14 ticks: 13 intervals
CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
CHROME_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--window-size=1440,960")
WAIT_S = 30


def _browser_missing() -> str | None:
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.exists()]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("the selenium package")
    return ", ".join(missing) or None


@pytest.fixture(scope="module")
def browser():
    missing = _browser_missing()
    if missing:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true but the browser test cannot run: missing {missing} (make test installs them)")
        pytest.skip(f"missing {missing}: apt-get install chromium chromium-driver (CI installs them)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="arm_label_chromium_")
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in (*CHROME_FLAGS, f"--user-data-dir={profile}"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    yield driver
    driver.quit()
    shutil.rmtree(profile, ignore_errors=True)


def _hashes(bag: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(bag.iterdir())}


def _copy_bag(tmp_path: Path) -> Path:
    bag = tmp_path / "bags" / BAG.name
    shutil.copytree(BAG, bag)
    return bag


def _wait_ready(driver) -> None:
    from selenium.webdriver.support.ui import WebDriverWait

    WebDriverWait(driver, WAIT_S).until(lambda d: d.execute_script("return document.body.dataset.ready") == "true")


def _keys(driver, *keys: str | tuple[str, str]) -> None:
    """Type keys one by one; a (modifier, key) pair is typed as a chord (shift held down)."""
    from selenium.webdriver.common.action_chains import ActionChains

    for k in keys:
        chain = ActionChains(driver)
        if isinstance(k, tuple):
            chain.key_down(k[0]).send_keys(k[1]).key_up(k[0])
        else:
            chain.send_keys(k)
        chain.perform()


def _shown(driver) -> dict:
    """What the page shows: each interval's label (timeline cells), success, the episode counter."""
    return driver.execute_script("""
        const cells = [...document.querySelectorAll('#timeline .cell')];
        return {labels: cells.map(c => c.dataset.label === 'none' ? null : Number(c.dataset.label)),
                suggested: cells.map(c => !!c.querySelector('.suggested')),
                success: document.getElementById('success').dataset.success === 'true',
                count: document.querySelector('#episode-list li.current .ep-count').textContent,
                rate: document.getElementById('rate').textContent};""")


def _wait_saved(driver, dest: Path, labels: list, success: bool) -> dict:
    """The page says saved and the file holds exactly `labels` and `success`."""
    from selenium.webdriver.support.ui import WebDriverWait

    def saved(d) -> dict | None:
        if d.execute_script("return document.getElementById('save-status').dataset.state") != "saved":
            return None
        body = json.loads(dest.read_text()) if dest.is_file() else None
        return body if body and body["labels"] == labels and body["success"] == success else None

    try:
        return WebDriverWait(driver, WAIT_S).until(saved)
    except Exception:  # noqa: BLE001 - report what the file and the page hold instead
        raise AssertionError(f"file {dest.read_text() if dest.is_file() else 'missing'}, page {_shown(driver)}, "
                             f"status {driver.find_element('id', 'save-status').text!r}") from None


def test_label_an_episode_by_keystrokes(browser, tmp_path):
    from selenium.webdriver.common.keys import Keys

    bag = _copy_bag(tmp_path)
    before = _hashes(bag)
    server = LabelServer([str(bag), "--preset", "trossen_aloha", "--cache", str(tmp_path / "cache")], tmp_path)
    try:
        browser.get(server.url)
        _wait_ready(browser)
        assert _shown(browser)["labels"] == [None] * 13
        _keys(browser, "+", "+", "+", "-", Keys.ARROW_LEFT, " ", "=", "+", "+", "-", "0", "0")  # fix 3 with <-
        _keys(browser, (Keys.SHIFT, Keys.ARROW_RIGHT), "-")  # a range: intervals 10 and 11
        _keys(browser, "+", "u", " ")  # a wrong label on the last interval, undone, then the right one
        typed = [1, 1, 1, 0, 1, 1, 1, -1, 0, 0, -1, -1, 0]
        dest = tmp_path / "bags" / f"{BAG.name}.labels.json"
        _keys(browser, "s")
        _wait_saved(browser, dest, typed, True)
        _keys(browser, "s")
        body = _wait_saved(browser, dest, typed, False)
        assert body["source"] == "human" and body["episode"] == BAG.name
        shown = _shown(browser)
        assert shown["labels"] == typed and shown["count"] == "13/13" and shown["rate"].startswith("15 labels")

        browser.refresh()
        _wait_ready(browser)
        shown = _shown(browser)
        assert shown["labels"] == typed and shown["success"] is False and shown["count"] == "13/13"
    finally:
        server.stop()
    # the file is where training looks, with the sampler's ticks, and the bag is untouched
    assert labels_path(bag) == dest
    truth = load_labels(BAG.parent / f"{BAG.name}.truth.json")
    assert load_labels(dest).tick_ns.tolist() == truth.tick_ns.tolist()
    assert _hashes(bag) == before


def test_model_suggestions_are_shaded_and_accepted_with_enter(browser, tmp_path):
    from selenium.webdriver.common.keys import Keys

    bag = _copy_bag(tmp_path)
    server = LabelServer([str(bag), "--preset", "trossen_aloha", "--cache", str(tmp_path / "cache"),
                          "--model", str(ROOT / "models" / "arm_sim_cnn")], tmp_path)
    try:
        browser.get(server.url)
        _wait_ready(browser)
        shown = _shown(browser)
        assert shown["labels"] == [None] * 13 and all(shown["suggested"])
        suggestion = browser.execute_script("return ep.suggestion")
        opacity = browser.execute_script(
            "return [...document.querySelectorAll('#timeline .suggested')].map(r => Number(r.getAttribute('fill-opacity')))")
        order = sorted(range(13), key=lambda i: suggestion["confidence"][i])
        assert opacity[order[0]] < opacity[order[-1]]  # shading follows the model's confidence
        _keys(browser, Keys.HOME, (Keys.SHIFT, Keys.END), Keys.ENTER)  # select every interval, accept the model's labels
        dest = tmp_path / "bags" / f"{BAG.name}.labels.json"
        _wait_saved(browser, dest, suggestion["labels"], suggestion["success"])
        _keys(browser, Keys.HOME, "-")
        _wait_saved(browser, dest, [-1, *suggestion["labels"][1:]], suggestion["success"])
    finally:
        server.stop()


def _another_tab_saves(url: str, labels: list, success: bool) -> None:
    """What a second tab does: read the episode's revision and save over it (HTTP, as the page does)."""
    base, token = url.split("/?")[0], url.split("token=")[1]
    etag = call(f"{base}/api/episodes/0", token=token).json()["etag"]
    assert put_labels(base, 0, labels, success, etag, token=token).status == 200


def _wait_conflict(driver) -> str:
    from selenium.webdriver.support.ui import WebDriverWait

    WebDriverWait(driver, WAIT_S).until(lambda d: d.execute_script("return document.getElementById('conflict').open"))
    return driver.find_element("id", "conflict-text").text


def test_a_conflicting_save_is_merged_or_overwritten_as_chosen(browser, tmp_path):
    bag = _copy_bag(tmp_path)
    dest = tmp_path / "bags" / f"{BAG.name}.labels.json"
    server = LabelServer([str(bag), "--preset", "trossen_aloha", "--cache", str(tmp_path / "cache")], tmp_path)
    try:
        browser.get(server.url)
        _wait_ready(browser)
        _keys(browser, "+", "+")
        _wait_saved(browser, dest, [1, 1] + [None] * 11, False)
        _another_tab_saves(server.url, [1, 1, None, None, None, -1, -1] + [None] * 6, True)
        _keys(browser, "0")  # interval 2: refused, the file changed since the page's last save
        assert "1 of them" in _wait_conflict(browser)
        _keys(browser, "m")  # merge: mine where I labelled since loading (interval 2), theirs elsewhere
        merged = [1, 1, 0, None, None, -1, -1] + [None] * 6
        _wait_saved(browser, dest, merged, True)
        assert _shown(browser)["labels"] == merged and not browser.execute_script(
            "return document.getElementById('conflict').open")

        _another_tab_saves(server.url, [None] * 13, False)
        _keys(browser, "-")  # interval 3
        _wait_conflict(browser)
        browser.find_element("id", "conflict-overwrite").click()  # keep mine, drop theirs
        _wait_saved(browser, dest, [1, 1, 0, -1, None, -1, -1] + [None] * 6, True)
    finally:
        server.stop()


def _at(driver) -> dict:
    """The episode shown and the interval the cursor is on (the page's own state)."""
    return driver.execute_script("""
        const s = ep.suggestion;
        return {name: ep.name, cursor: cursor, order: s.order, sure: s.sure, labels: s.labels, success: s.success,
                title: document.getElementById('interval-title').textContent};""")


def test_queue_order_uncertain_first_and_one_key_accept(browser, tmp_path, capsys):
    from arm_ros.cli import main

    bags = tmp_path / "bags"
    for name in ("episode_0900_regrasp", "episode_0901_drop", "episode_0902_stall"):
        shutil.copytree(ROOT / "bags" / name, bags / name)
    cache, model = str(tmp_path / "cache"), str(ROOT / "models" / "arm_sim_cnn")
    server = LabelServer([str(bags), "--preset", "trossen_aloha", "--cache", cache, "--model", model], tmp_path)
    try:
        browser.get(server.url)
        _wait_ready(browser)
        assert main(["queue", str(bags), "--preset", "trossen_aloha", "--cache", cache, "--model", model]) == 0
        queued = [Path(line.split()[0]).name for line in capsys.readouterr().out.splitlines()]
        listed = browser.execute_script("return summaries.map(s => s.name)")
        assert listed == queued and len(listed) == 3  # the page lists them in arm queue's order
        at = _at(browser)
        assert at["name"] == queued[0]  # and opens the most informative one
        unsure = [i for i in at["order"] if not at["sure"][i]]
        assert len(unsure) >= 2 and any(at["sure"])
        assert at["cursor"] == at["order"][0] and at["title"].startswith(f"interval {at['order'][0] + 1} of")

        _keys(browser, "a")  # one key: every interval the model is sure of takes its label
        dest = bags / f"{queued[0]}.labels.json"
        accepted = [label if ok else None for label, ok in zip(at["labels"], at["sure"])]
        _wait_saved(browser, dest, accepted, at["success"])
        assert _at(browser)["cursor"] == unsure[0]  # then the most uncertain interval left
        _keys(browser, "-")  # a person's label there; the cursor moves on to the next interval
        accepted[unsure[0]] = -1
        _wait_saved(browser, dest, accepted, at["success"])
        _keys(browser, "j")
        assert _at(browser)["cursor"] == unsure[1]  # j: the next most uncertain unlabelled interval
        assert "accept every interval the model is sure of" in browser.find_element("id", "keys").text
        _keys(browser, "n")  # the next episode in the queue's order, shown once the page has fetched it
        from selenium.webdriver.support.ui import WebDriverWait

        WebDriverWait(browser, WAIT_S).until(lambda d: d.execute_script("return ep.name") != queued[0])
        assert _at(browser)["name"] == queued[1]
    finally:
        server.stop()
