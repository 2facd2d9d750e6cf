"""`arm queue`: the episodes to label next, most informative first (pipeline.queue has the signals and the score)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from arm_ros.cli.common import (
    add_runtime_args,
    add_sampling_args,
    add_task_args,
    command,
    naming,
    setup_inference,
    task_choice,
)
from arm_ros.core.errors import ArmError


def register(sub: argparse._SubParsersAction) -> None:
    q = command(sub, "queue", "the episodes to label next, most informative first, with the reason", """\
  arm queue demos/ --preset trossen_aloha --model models/my_arm -n 5     # then: arm label $(...) --model ...
  arm queue demos/ --model models/my_arm -n 10 --json queue.json          # every episode's signals too

Prints one line per episode, the most informative first: the bag, its score (0-7) and the reason (the
strongest signal: a predicted fall, a success flag the completion head contradicts, an unsure interval
head, overlapping windows or causal and MIMO outputs that disagree). Episodes a person labelled
completely are left out. docs/training.md, "Asking where it matters", has the formula.""")
    q.add_argument("paths", nargs="+", metavar="BAG", help="bag directories, .mcap files, or folders of them")
    q.add_argument("-n", type=int, default=10, metavar="N", help="how many episodes to print (default: 10)")
    q.add_argument("--json", type=Path, default=None, metavar="FILE",
                   help="also write every episode's score, terms, reason and per-interval uncertainty here")
    add_task_args(q)
    add_sampling_args(q)
    add_runtime_args(q)
    q.set_defaults(handler=cmd_queue)


def cmd_queue(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from arm_ros.core.atomic import atomic_path
    from arm_ros.io.discover import find_bags
    from arm_ros.pipeline.cache import clean_cache
    from arm_ros.pipeline.queue import rank_bags

    if args.n < 1:
        raise ArmError(f"-n: at least one episode, got {args.n}")
    choice = task_choice(args)
    bags = find_bags(args.paths)
    if not bags:
        raise ArmError(f"no bags found in {' '.join(map(str, args.paths))}")
    engine, preset, sampling = setup_inference(args)
    clean_cache(args.cache)
    with tqdm(total=len(bags), desc="ranking", unit="bag") as bar:
        ranks, failures = rank_bags(bags, engine, preset, sampling, tasks=choice, cache_dir=args.cache,
                                    progress=lambda _: bar.update(1))
    todo = [r for r in ranks if not r.done]
    width = max((len(str(r.bag)) for r in todo[:args.n]), default=0)
    for r in todo[:args.n]:
        print(f"{str(r.bag):{width}}  {r.score:5.2f}  {r.reason}")
    if args.json:
        try:
            with atomic_path(args.json) as tmp:
                tmp.write_text(json.dumps({"model": engine.model_id, "episodes": [r.as_json() for r in ranks]}, indent=1))
        except OSError as exc:
            raise ArmError(f"--json {args.json}: cannot write it ({exc.strerror or exc})") from None
    done = len(ranks) - len(todo)
    print(f"{min(args.n, len(todo))} of {len(todo)} episodes to label" + (f"; {done} labelled by a person left out"
          if done else "") + f"; model {engine.model_id}", file=sys.stderr)
    for bag, error in failures.items():
        print(f"skipped {naming(bag, error)}", file=sys.stderr)
    return 1 if failures else 0
