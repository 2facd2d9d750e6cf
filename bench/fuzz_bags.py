"""Bag fuzzer: mutated copies of the sample bags through `arm inspect` and `arm annotate`.

Bases: the three sample bags (MCAP) and sqlite3 copies of them written with arm_ros.io.writer.
Mutations (one per copy, round robin over kinds and bases, seeded):
  flip        bytes flipped at random offsets of the storage file
  truncate    the storage file cut at a random offset (a recorder killed mid-write)
  drop_chunk  MCAP chunk records removed (the index then points at the wrong bytes)
  delete_rows sqlite3 message rows deleted (metadata.yaml's counts then disagree)
  zero_page   a sqlite3 page overwritten with zeros
  no_metadata metadata.yaml removed
  bad_counts  metadata.yaml with wrong message counts
  bad_yaml    metadata.yaml with bytes flipped
  rename      a topic renamed in the files (rewritten) or only in metadata.yaml
  bad_length  some messages re-serialised with a wrong length (truncated, padded, a length field changed)

Each copy runs `arm inspect` and `arm annotate` in subprocesses (--timeout, 60 s); a run is
  a traceback  if stderr holds a Python traceback,
  a hang       if it ran past the timeout,
  clear        if it exits 0, or its error lines are single lines that each name the copy,
and every file of the copy is hashed before and after (inputs unchanged). `--batch B` runs
each command on B copies per process (one start-up for B); a batch with a traceback, a hang or an
error that stops the whole run is re-run copy by copy, so every outcome belongs to one copy.

    .venv/bin/python bench/fuzz_bags.py --mutants 500 --jobs 2 --batch 10
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import shutil
import sqlite3
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from arm_ros.io.writer import BagWriter
from arm_ros.testing.wild import bag_messages, copy_bag

ROOT = Path(__file__).resolve().parent.parent
ARM = [sys.executable, "-m", "arm_ros.cli"]
SAMPLES = sorted(p for p in (ROOT / "bags").iterdir() if p.is_dir())
MCAP_MAGIC = b"\x89MCAP0\r\n"


# -- mutations: each takes a copy of a base bag directory and damages it in place --------------------
def storage_file(bag: Path) -> Path:
    return next(p for p in sorted(bag.iterdir()) if p.suffix in (".mcap", ".db3"))


def flip(bag: Path, rng: random.Random) -> str:
    path = storage_file(bag)
    data = bytearray(path.read_bytes())
    n = rng.choice([1, 4, 32, 256])
    for _ in range(n):
        data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    path.write_bytes(bytes(data))
    return f"{n} bits of {path.name}"


def truncate(bag: Path, rng: random.Random) -> str:
    path = storage_file(bag)
    data = path.read_bytes()
    cut = rng.randrange(len(data))
    path.write_bytes(data[:cut])
    return f"{path.name} cut at {cut} of {len(data)} bytes"


def mcap_records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of each record after the magic, up to the footer."""
    out, pos = [], len(MCAP_MAGIC)
    while pos + 9 <= len(data):
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        out.append((op, pos, pos + 9 + length))
        if op == 0x02:  # footer
            break
        pos += 9 + length
    return out


def drop_chunk(bag: Path, rng: random.Random) -> str:
    path = storage_file(bag)
    data = path.read_bytes()
    chunks = [(s, e) for op, s, e in mcap_records(data) if op == 0x06]
    drop = sorted(rng.sample(chunks, rng.randint(1, max(1, len(chunks) - 1))))  # all of them: an empty file
    for s, e in reversed(drop):
        data = data[:s] + data[e:]
    path.write_bytes(data)
    return f"{len(drop)} of {len(chunks)} chunks of {path.name}"


def delete_rows(bag: Path, rng: random.Random) -> str:
    path = storage_file(bag)
    n = rng.choice([1, 10, 300, 2000])
    with sqlite3.connect(path) as db:
        db.execute("DELETE FROM messages WHERE id IN (SELECT id FROM messages ORDER BY random() LIMIT ?)", (n,))
    return f"{n} rows of {path.name}"


def zero_page(bag: Path, rng: random.Random) -> str:
    path = storage_file(bag)
    data = bytearray(path.read_bytes())
    size = struct.unpack_from(">H", data, 16)[0] or 65536
    page = rng.randrange(len(data) // size)
    data[page * size:(page + 1) * size] = bytes(size)
    path.write_bytes(bytes(data))
    return f"page {page} of {len(data) // size} of {path.name}"


def metadata(bag: Path) -> dict:
    return yaml.safe_load((bag / "metadata.yaml").read_text())


def no_metadata(bag: Path, rng: random.Random) -> str:
    (bag / "metadata.yaml").unlink()
    return "metadata.yaml removed"


def bad_counts(bag: Path, rng: random.Random) -> str:
    meta = metadata(bag)
    info = meta["rosbag2_bagfile_information"]
    for topic in info["topics_with_message_count"]:
        topic["message_count"] = rng.choice([0, 1, topic["message_count"] * 2, rng.randrange(10**6)])
    info["message_count"] = rng.choice([0, info["message_count"] + 7])
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    return "wrong counts in metadata.yaml"


def bad_yaml(bag: Path, rng: random.Random) -> str:
    path = bag / "metadata.yaml"
    data = bytearray(path.read_bytes())
    for _ in range(rng.choice([1, 8, 64])):
        data[rng.randrange(len(data))] = rng.randrange(256)
    path.write_bytes(bytes(data))
    return "bytes of metadata.yaml replaced"


def rewrite(bag: Path, change) -> None:  # noqa: ANN001 - change(topic, type, t, raw) -> (topic, raw) | None
    """Rewrite the bag's messages through BagWriter (same storage), each passed through `change`."""
    storage = "mcap" if storage_file(bag).suffix == ".mcap" else "sqlite3"
    messages = bag_messages(bag)
    tmp = bag.parent / ".rewrite" / bag.name  # same name: BagWriter names the file after its directory
    with BagWriter(tmp, storage) as writer:
        for topic, msgtype, t, raw in messages:
            new = change(topic, msgtype, t, raw)
            if new is not None:
                writer.write_raw(new[0], msgtype, t, new[1])
    shutil.rmtree(bag)
    tmp.rename(bag)
    tmp.parent.rmdir()


def rename(bag: Path, rng: random.Random) -> str:
    meta = metadata(bag)
    topics = [t["topic_metadata"]["name"] for t in meta["rosbag2_bagfile_information"]["topics_with_message_count"]]
    old = rng.choice(topics)
    new = old + rng.choice(["_x", "/renamed"]) if rng.random() < 0.8 else old.upper()
    if rng.random() < 0.5:
        for t in meta["rosbag2_bagfile_information"]["topics_with_message_count"]:
            if t["topic_metadata"]["name"] == old:
                t["topic_metadata"]["name"] = new
        (bag / "metadata.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
        return f"{old} -> {new} in metadata.yaml only"
    rewrite(bag, lambda topic, _, __, raw: (new if topic == old else topic, raw))
    return f"{old} -> {new} in the files"


def wrong_length(raw: bytes, rng: random.Random) -> bytes:
    how = rng.randrange(3)
    if how == 0:
        return raw[:rng.randrange(len(raw))]
    if how == 1:
        return raw + bytes(rng.randrange(256) for _ in range(rng.choice([1, 3, 64])))
    offset = rng.randrange(4, max(5, len(raw) - 4)) & ~3  # a CDR u32 (sequence or string length)
    value = rng.choice([0, 1, len(raw), len(raw) * 8, 0x7FFFFFFF, 0xFFFFFFFF])
    return raw[:offset] + struct.pack("<I", value) + raw[offset + 4:]


def bad_length(bag: Path, rng: random.Random) -> str:
    share = rng.choice([0.01, 0.1, 0.5])
    topic = rng.choice([None, "/follower_left/joint_states", "/cam_high/camera/color/image_rect_raw/compressed"])
    count = [0]

    def change(t: str, _: str, __: int, raw: bytes):
        if (topic is None or t == topic) and rng.random() < share:
            count[0] += 1
            return t, wrong_length(raw, rng)
        return t, raw

    rewrite(bag, change)
    return f"{count[0]} messages of {topic or 'every topic'} with wrong lengths"


STORAGE_ONLY = {"drop_chunk": "_mcap", "delete_rows": "_sqlite3", "zero_page": "_sqlite3"}  # base name suffix
MUTATIONS = {"flip": flip, "truncate": truncate, "drop_chunk": drop_chunk, "delete_rows": delete_rows,
             "zero_page": zero_page, "no_metadata": no_metadata, "bad_counts": bad_counts, "bad_yaml": bad_yaml,
             "rename": rename, "bad_length": bad_length}


# -- runs ---------------------------------------------------------------------------------------------
@dataclass
class Mutant:
    index: int
    kind: str
    base: str
    what: str
    bag: Path
    before: dict[str, str] = field(default_factory=dict)
    results: dict[str, str] = field(default_factory=dict)  # command -> outcome
    details: dict[str, str] = field(default_factory=dict)  # command -> the line that decided it


def digest(bag: Path) -> dict[str, str]:
    return {str(p.relative_to(bag)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(bag.rglob("*")) if p.is_file()}


def make_bases(work: Path) -> list[Path]:
    bases = []
    for sample in SAMPLES:
        shutil.copytree(sample, work / "bases" / f"{sample.name}_mcap")
        bases.append(work / "bases" / f"{sample.name}_mcap")
        bases.append(copy_bag(sample, work / "bases" / f"{sample.name}_sqlite3", "sqlite3"))
    return bases


def make_mutant(index: int, bases: list[Path], work: Path, rng: random.Random) -> Mutant:
    kind = list(MUTATIONS)[index % len(MUTATIONS)]
    fits = [b for b in bases if b.name.endswith(STORAGE_ONLY.get(kind, ""))]
    base = fits[(index // len(MUTATIONS) + index) % len(fits)]
    bag = work / "mutants" / f"m{index:04d}" / base.name
    shutil.copytree(base, bag)
    what = MUTATIONS[kind](bag, rng)
    return Mutant(index, kind, base.name, what, bag, before=digest(bag))


def error_lines(stderr: str) -> list[str]:
    """What a run told the user went wrong: every stderr line but progress bars and warnings."""
    lines = [ln.strip() for chunk in stderr.splitlines() for ln in chunk.split("\r")]
    return [ln for ln in lines if ln and not ln.startswith(("annotating", "WARNING", "warning:"))
            and "it/s]" not in ln and "bag/s]" not in ln]


def judge(mutant: Mutant, rc: int | None, stderr: str) -> tuple[str, str]:
    """(outcome, the deciding line) of one command on one copy."""
    if rc is None:
        return "hang", "timeout"
    if "Traceback (most recent call last)" in stderr:
        return "traceback", stderr.strip().splitlines()[-1]
    if rc == 0:
        return "read", ""
    own = [ln for ln in error_lines(stderr) if str(mutant.bag) in ln or mutant.bag.name in ln]
    if rc in (1, 2) and own:
        return "clear", own[0]
    return "unclear", (error_lines(stderr) or [f"rc {rc}, no message"])[0]


def run(cmd: list[str], timeout: float) -> tuple[int | None, str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env)
        return out.returncode, out.stderr
    except subprocess.TimeoutExpired as exc:
        return None, exc.stderr.decode() if isinstance(exc.stderr, bytes) else (exc.stderr or "")


def command(name: str, mutants: list[Mutant], work: Path) -> list[str]:
    """`arm inspect` or `arm annotate` over the copies (one process for all of them)."""
    bags = [str(m.bag) for m in mutants]
    if name == "inspect":
        return ARM + ["inspect", *bags, "--preset", "trossen_aloha"]
    out = work / "out" / f"a{mutants[0].index:04d}"
    return ARM + ["annotate", *bags, "--preset", "trossen_aloha", "--out", str(out), "--cache", str(work / "cache"),
                  "--no-plots", "--threads", "1"]


def judge_batch(name: str, batch: list[Mutant], rc: int | None, stderr: str) -> bool:
    """Give each copy of a batch its outcome; False when the batch must be re-run copy by copy (a hang,
    a traceback, or an error that stopped the whole run, so that no copy can be told apart)."""
    if rc is None or "Traceback (most recent call last)" in stderr or rc not in (0, 1):
        return False
    for m in batch:
        own = [ln for ln in error_lines(stderr) if str(m.bag) in ln]
        m.results[name], m.details[name] = ("clear", own[0]) if own else ("read", "")
    return True


def fuzz_batch(batch: list[Mutant], work: Path, timeout: float) -> None:
    for name in ("inspect", "annotate"):
        if len(batch) > 1 and judge_batch(name, batch, *run(command(name, batch, work), timeout * len(batch))):
            continue
        for m in batch:
            m.results[name], m.details[name] = judge(m, *run(command(name, [m], work), timeout))


# -- the table ----------------------------------------------------------------------------------------
COLUMNS = ("mutants", "runs", "read", "clear errors", "unclear", "tracebacks", "hangs", "inputs changed")


def tally(mutants: list[Mutant]) -> dict[str, Counter]:
    rows: dict[str, Counter] = {}
    for m in mutants:
        for key in (m.kind, "all"):
            row = rows.setdefault(key, Counter())
            row["mutants"] += 1
            row["inputs changed"] += digest(m.bag) != m.before
            for outcome in m.results.values():
                row["runs"] += 1
                row[{"clear": "clear errors", "traceback": "tracebacks", "hang": "hangs"}.get(outcome, outcome)] += 1
    return {k: rows[k] for k in [*MUTATIONS, "all"] if k in rows}


def print_table(rows: dict[str, Counter], header: str) -> None:
    print(header)
    print(f"{'mutation':12}" + "".join(f"{c:>15}" for c in COLUMNS))
    for kind, row in rows.items():
        print(f"{kind:12}" + "".join(f"{row[c]:>15}" for c in COLUMNS))


def machine() -> str:
    info = Path("/proc/cpuinfo").read_text()
    model = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")), "?")
    return f"{model}, {os.cpu_count()} cores, load {' '.join(f'{x:.1f}' for x in os.getloadavg())}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mutants", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2, help="copies fuzzed at once")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds one command may take on one copy")
    ap.add_argument("--batch", type=int, default=1, metavar="B", help="copies per inspect/annotate process")
    ap.add_argument("--json", type=Path, default=None, help="also write the counts and every outcome here")
    ap.add_argument("--keep", type=Path, default=None, help="work in this folder and keep it (default: a temp dir)")
    args = ap.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="arm_fuzz_"))
    t0 = time.monotonic()
    rng = random.Random(args.seed)
    bases = make_bases(work)
    mutants = [make_mutant(i, bases, work, rng) for i in range(args.mutants)]
    batches = [mutants[k:k + args.batch] for k in range(0, len(mutants), args.batch)]
    done = []

    def fuzz(batch: list[Mutant]) -> None:
        fuzz_batch(batch, work, args.timeout)
        done.extend(batch)
        print(f"{len(done)}/{len(mutants)} mutants, {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)

    with ThreadPoolExecutor(args.jobs) as pool:
        list(pool.map(fuzz, batches))
    rows = tally(mutants)
    print_table(rows, f"{args.mutants} mutants (seed {args.seed}) of {len(bases)} bases, {args.jobs} jobs, "
                      f"{time.monotonic() - t0:.0f} s; {machine()}")
    for m in mutants:
        for cmd, outcome in m.results.items():
            if outcome in ("traceback", "hang", "unclear"):
                print(f"  {outcome}: m{m.index:04d} {m.kind} ({m.what}) {cmd}: {m.details[cmd]}")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "mutants": [
            {"index": m.index, "kind": m.kind, "base": m.base, "what": m.what, "results": m.results,
             "details": m.details} for m in mutants]}, indent=1))
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    bad = rows["all"]
    return 1 if bad["tracebacks"] or bad["hangs"] or bad["unclear"] or bad["inputs changed"] else 0


if __name__ == "__main__":
    sys.exit(main())
