"""How often does the transfer expert (arm_ros.sim.expert) finish the task when it cuts in? Physics only.

For each seed and cut-in state (the scripted operator's variant stepped to a time, as
`expert.scripted_episode` does, plus a cube moved out of reach), the expert takes over to the end
(`expert.take_over`, at most --max-s). Prints the table state | script variant @ cut | first stage |
success / takeovers | re-planned | mean takeover s, and the totals; success is the sim truth's rule
(the episode's dense progress ends at 1.0).

    .venv/bin/python bench/expert_bench.py --seeds 0 6            # seeds 0-5, about 7 CPU minutes
"""
from __future__ import annotations

import argparse
import os
from collections import defaultdict

os.environ.setdefault("MUJOCO_GL", "egl")

# (state, script variant, cut-in time in script seconds at slowdown 1)
CASES = [
    ("untouched, the cube just set down", "success", 0.0),
    ("reaching for the cube", "success", 2.5),
    ("grasping it on the table", "success", 3.4),
    ("in the right gripper, carried", "success", 4.5),
    ("held in the middle, left arm coming", "success", 6.5),
    ("handover, left gripper pushing in", "success", 7.2),
    ("handover, left gripper shutting", "success", 8.0),
    ("in the left gripper, right letting go", "success", 9.0),
    ("dropped on the table", "drop", 6.0),
    ("dropped, the right arm backing off", "drop", 9.0),
    ("missed, shutting beside the cube", "miss", 3.0),
    ("missed, hovering shut", "miss", 7.0),
    ("picked up again after a drop", "regrasp", 8.5),
    ("moved out of the right arm's reach", "success", 0.5),
]
OUT_OF_REACH = (-0.45, 0.9, 0.02)  # on the table's far left corner, about 1 m from the right arm's base


def run_case(seed: int, case: int, slowdown: float, max_s: float) -> tuple[int, int, str, str, bool, float]:
    from arm_ros.sim.expert import scripted_episode, take_over

    label, variant, cut = CASES[case]
    episode = scripted_episode(seed, variant, cut * slowdown, slowdown)
    if label.startswith("moved out"):
        physics = episode.env.physics
        physics.named.data.qpos["red_box_joint"][:3] = OUT_OF_REACH
        physics.named.data.qvel["red_box_joint"][:] = 0
        physics.forward()
    takeover = take_over(episode, max_s=max_s, slowdown=slowdown)
    return seed, case, takeover.outcome, takeover.stages[0], len(takeover.stages) > 1, len(takeover.actions) * takeover.dt


def main() -> None:
    from arm_ros.sim.rollout import map_processes

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs=2, default=(0, 6), metavar=("START", "STOP"), help="seeds START..STOP-1")
    ap.add_argument("--slowdown", type=float, default=1.0, help="the script's and the expert's pace (cut times scale)")
    ap.add_argument("--max-s", type=float, default=40.0, help="longest takeover, sim seconds")
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args()
    jobs = [(s, c) for s in range(*args.seeds) for c in range(len(CASES))]
    rows: dict[int, list] = defaultdict(list)
    for seed, case, outcome, stage, replanned, secs in map_processes(
            run_case, *zip(*jobs), [args.slowdown] * len(jobs), [args.max_s] * len(jobs), workers=args.workers):
        rows[case].append((seed, outcome, stage, replanned, secs))
    print("| state | variant @ cut | first stage | success | re-planned | mean s |")
    print("| --- | --- | --- | ---: | ---: | ---: |")
    for case, (label, variant, cut) in enumerate(CASES):
        r = rows[case]
        stages = "/".join(sorted({x[2] for x in r}))
        wins = sum(x[1] == "success" for x in r)
        outcome = f"{wins} / {len(r)}" if wins or not label.startswith("moved out") else \
            f"cannot {sum(x[1] == 'cannot' for x in r)} / {len(r)}"
        print(f"| {label} | {variant} @ {cut * args.slowdown:g} s | {stages} | {outcome} | "
              f"{sum(x[3] for x in r)} | {sum(x[4] for x in r) / len(r):.1f} |")
    finishable = [x for case, r in rows.items() if not CASES[case][0].startswith("moved out") for x in r]
    failed = [(CASES[c][0], x[0], x[1]) for c, r in rows.items() for x in r
              if (x[1] != "success") != CASES[c][0].startswith("moved out")]
    print(f"\nsuccess {sum(x[1] == 'success' for x in finishable)} / {len(finishable)} where the task can be "
          f"finished; not as expected: {failed or 'none'}")


if __name__ == "__main__":
    main()
