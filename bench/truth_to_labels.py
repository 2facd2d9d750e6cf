"""What a person would label, from the sim's ground truth: tri-state + success only (docs/training.md's
cold-start check).

For each `<bag>.truth.json` in FOLDER, write `OUT/<bag>.labels.json` with source "human", the
tri-state labels the labelling rule gives from the sim's progress (`core.labels.labels_from_progress`,
what the truth file already holds) and the success flag, and nothing else: no progress, no
completion marks, so training sees what a person gives. `--first N` labels only the first N
episodes by name (the pseudo-label loop's "10 labelled episodes"). `--move-truth DIR` moves the
truth files out of FOLDER, so that nothing trains on them by accident.

    .venv/bin/python bench/truth_to_labels.py /tmp/train/moved/train --out /tmp/train/moved/human
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

from arm_ros.core.labels import LABEL_THRESHOLD, labels_from_progress, load_labels, write_labels


def follows_rule(labels: np.ndarray, progress: np.ndarray) -> bool:
    """Whether the truth's labels are the labelling rule applied to its progress. The sim labels from the
    unrounded progress and stores it to 4 decimals, so a change within that rounding of the threshold
    may fall either way."""
    rule = labels_from_progress(progress)
    delta = np.abs(np.diff(np.asarray(progress, np.float64)))
    return bool(np.all((rule == labels) | (np.abs(delta - LABEL_THRESHOLD) <= 1e-4)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folder", type=Path, help="a folder of sim bags with <bag>.truth.json beside them")
    p.add_argument("--out", type=Path, required=True, help="folder for the <bag>.labels.json files")
    p.add_argument("--first", type=int, default=None, metavar="N", help="label only the first N episodes by name")
    p.add_argument("--move-truth", type=Path, default=None, metavar="DIR", help="move the truth files here")
    args = p.parse_args(argv)
    truths = sorted(args.folder.glob("*.truth.json"))[:args.first]
    if not truths:
        print(f"{args.folder}: no .truth.json files", file=sys.stderr)
        return 2
    successes = 0
    for path in truths:
        truth = load_labels(path)
        if not follows_rule(truth.labels, truth.progress):
            print(f"{path}: labels differ from the labelling rule applied to its progress", file=sys.stderr)
            return 1
        write_labels(args.out / f"{truth.episode}.labels.json", truth.episode, truth.tick_ns, truth.labels.tolist(),
                     truth.success, "human")
        successes += truth.success
    if args.move_truth:
        args.move_truth.mkdir(parents=True, exist_ok=True)
        for path in sorted(args.folder.glob("*.truth.json")):
            shutil.move(path, args.move_truth / path.name)
    print(f"{len(truths)} episodes labelled ({successes} successful) in {args.out}")
    return 0

if __name__ == "__main__":
    sys.exit(main())
