"""The README's "Training your own model" loop runs as written, end to end (issue 23): label 5 episodes,
train, `arm queue` the 5 to label next, label them in the queue's order, retrain, pseudo-label the rest,
train on labels and pseudo-labels, evaluate.

Each command of the README's block runs in bash, exactly as printed, in a scratch folder. Its
data/my_robot holds freshly recorded sim bags at the smallest scale (the shortest variants, success,
drop and miss, at script speed; 64x48 cameras at 2 Hz), named as the README names them and with
their truth moved away; data/my_robot_eval holds held-out bags with the truth beside them. The
person at the browser is played by a client of `arm label`'s HTTP API (the page's own calls) who
types the sim's truth for the episodes in the order the page lists them, then presses Ctrl+C.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from arm_ros.core.labels import EpisodeLabels, load_labels
from labeler.labelkit import Served, call, put_labels
from test_docs_commands import ROOT, blocks, commands

pytestmark = pytest.mark.slow

BLOCK_MARK = "data/my_robot stands for your own recordings"
TRAIN_EPISODES, EVAL_EPISODES = 16, 3
RECORD = ["--variants", "success,drop,miss", "--slowdown", "1", "1", "--width", "64", "--height", "48", "--camera-hz", "2",
          "--workers", "2"]
TIMEOUT_S = 600  # one command; `arm train`'s defaults take about a minute here


def readme_loop() -> list[str]:
    (block,) = [b for b in blocks(ROOT / "README.md") if b.lang == "bash" and BLOCK_MARK in b.note]
    return commands(block.text)


class Labelling(Served):
    """One `arm label` command as a person runs it in a terminal, in bash as the README prints it; stopped
    with Ctrl+C (SIGINT to its process group)."""

    def __init__(self, command: str, cwd: Path, env: dict[str, str]) -> None:
        super().__init__(["bash", "-c", command], cwd, env, TIMEOUT_S)
        self.base, self.token = self.url.split("/?token=")

    def get(self, path: str) -> dict | list:
        reply = call(f"{self.base}{path}", token=self.token)
        assert reply.status == 200, (path, reply.status, reply.body)
        return reply.json()

    def label(self, index: int, truth_dir: Path, accept_sure: bool = False) -> tuple[str, list[bool]]:
        """Label episode `index` as the sim's truth says and set its success flag; with `accept_sure`, first
        press `a` (the model's label for every interval it is sure of) and type the truth for the rest.
        Returns its name, the labels saved and which intervals were typed."""
        episode = self.get(f"/api/episodes/{index}")
        truth = load_labels(truth_dir / f"{episode['name']}.truth.json")
        assert len(episode["labelable"]) == len(truth.labels), episode["name"]
        typed = [bool(ok) for ok in episode["labelable"]]
        labels = [int(v) if ok else None for v, ok in zip(truth.labels, typed)]
        if accept_sure:
            hint = episode["suggestion"]
            for i, sure in enumerate(hint["sure"]):
                if sure and typed[i]:
                    labels[i], typed[i] = hint["labels"][i], False
        reply = put_labels(self.base, index, labels, truth.success, episode["etag"], token=self.token)
        assert reply.status == 200, (episode["name"], reply.status, reply.body)
        return episode["name"], labels, typed

    def ctrl_c(self) -> None:
        """Stop it as the page says, with Ctrl+C: it ends as a terminal's Ctrl+C ends a program (130), in
        one piece."""
        os.killpg(self.proc.pid, signal.SIGINT)
        assert self.proc.wait(timeout=60) == 128 + signal.SIGINT, "".join(self.output)
        self.output.extend(iter(self.lines.get, ""))
        assert "Traceback" not in "".join(self.output), "".join(self.output)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> tuple[Path, dict[str, str], Path]:
    """data/my_robot (ep_0000..ep_0015, no labels), data/my_robot_eval (truth beside) and the truth apart."""
    work = tmp_path_factory.mktemp("readme_loop")
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
               XDG_CACHE_HOME=str(work / ".cache"), PYTHONWARNINGS="ignore", MUJOCO_GL="egl")
    record = [sys.executable, "-m", "arm_ros.cli", "sim", "record", *RECORD]
    subprocess.run([*record, "--out", str(work / "rec"), "--episodes", str(TRAIN_EPISODES)], check=True, env=env,
                   capture_output=True, timeout=TIMEOUT_S)
    subprocess.run([*record, "--out", str(work / "data" / "my_robot_eval"), "--episodes", str(EVAL_EPISODES),
                    "--seed-start", "800"], check=True, env=env, capture_output=True, timeout=TIMEOUT_S)
    robot, truth = work / "data" / "my_robot", work / "truth"
    robot.mkdir()
    truth.mkdir()
    recorded = sorted(p for p in (work / "rec").iterdir() if p.is_dir())
    for i, bag in enumerate(recorded):  # the README's names; a rosbag2 folder may be renamed
        name = f"ep_{i:04d}"
        bag.rename(robot / name)
        text = (work / "rec" / f"{bag.name}.truth.json").read_text()
        (truth / f"{name}.truth.json").write_text(text.replace(f'"{bag.name}"', f'"{name}"'))
    shutil.rmtree(work / "rec")
    return work, env, truth


def test_the_readme_loop_runs_as_written(workspace):
    work, env, truth = workspace
    label_first, train, queue_next, label_next, retrain, pseudo, train_final, evaluate = readme_loop()
    assert label_first.startswith("arm label ") and "--model" not in label_first
    assert train.startswith("arm train ") and queue_next.startswith("arm queue ") and retrain == train
    assert label_next.startswith("arm label ") and "--model" in label_next and evaluate.startswith("arm eval ")
    assert pseudo.startswith("arm annotate ") and "--emit-labels" in pseudo and train_final.startswith("arm train ")

    def run(command: str) -> subprocess.CompletedProcess:
        done = subprocess.run(["bash", "-c", command], cwd=work, env=env, capture_output=True, text=True,
                              timeout=TIMEOUT_S)
        assert done.returncode == 0, f"`{command}` exited {done.returncode}\n{done.stderr[-2000:]}"
        return done

    robot = work / "data" / "my_robot"
    person = Labelling(label_first, work, env)
    listed = person.get("/api/episodes")
    assert [e["name"] for e in listed] == [f"ep_{i:04d}" for i in range(5)], "the brace expansion's 5 bags"
    first = [person.label(e["index"], truth)[0] for e in listed]
    person.ctrl_c()
    assert sorted(p.name for p in robot.glob("*.labels.json")) == [f"{n}.labels.json" for n in first]

    run(train)
    assert (work / "models" / "my_arm").exists()

    printed = run(queue_next).stdout.splitlines()
    asked = [Path(line.split()[0]).name for line in printed if line.strip()]
    assert len(asked) == 5 and not set(asked) & set(first), "5 episodes, none of those already labelled"

    person = Labelling(label_next, work, env)
    listed = person.get("/api/episodes")
    assert [e["name"] for e in listed[:5]] == asked, "the page opens the episodes in the queue's order"
    assert all(e["reason"] for e in listed[:5]) and len(listed) == TRAIN_EPISODES
    second = [person.label(e["index"], truth, accept_sure=True) for e in listed[:5]]
    person.ctrl_c()
    assert any(not all(typed) for _, _, typed in second), "`a` took some sure intervals"
    for name, sent, typed in second:
        saved, true = load_labels(robot / f"{name}.labels.json"), load_labels(truth / f"{name}.truth.json")
        assert saved.source == "human" and saved.success == true.success
        assert saved.labels.tolist() == [EpisodeLabels.UNLABELLED if v is None else v for v in sent]
        assert all(saved.labels[i] == true.labels[i] for i, t in enumerate(typed) if t), "typed: the truth"

    run(retrain)
    run(pseudo)
    pseudo_labels = {lab.episode: lab for lab in map(load_labels, (work / "out" / "pseudo" / "labels").glob("*.labels.json"))}
    rest = {f"ep_{i:04d}" for i in range(TRAIN_EPISODES)} - set(first) - {name for name, _, _ in second}
    assert rest <= set(pseudo_labels) and all(pseudo_labels[n].source == "pseudo" for n in rest)
    run(train_final)
    teacher, final = (json.loads((work / "models" / m / "config.json").read_text()) for m in ("my_arm", "my_arm_final"))
    assert len(teacher["train_episodes"]) == 10 < len(final["train_episodes"]), "the final model sees the rest too"

    report = run(evaluate).stdout
    assert re.search(rf"episodes \(successful / failed\)\s+{EVAL_EPISODES} \(", report), report
    assert re.search(r"progress MSE vs ground truth\s+0\.\d+", report), report
