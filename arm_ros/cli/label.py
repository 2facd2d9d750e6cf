"""`arm label`: label bags by keyboard in the browser (labeler: LabelSession + the web server)."""
from __future__ import annotations

import argparse
import logging
import secrets
import signal
from pathlib import Path

from arm_ros.cli.common import (
    add_cache_args,
    add_sampling_args,
    add_task_args,
    command,
    sampling_from,
    setup_inference,
    task_choice,
)
from arm_ros.core.errors import ArmError
from arm_ros.pipeline import annotation

LOCALHOST = "127.0.0.1"
DEFAULT_PORT = 8770


def register(sub: argparse._SubParsersAction) -> None:
    lb = command(sub, "label", "label bags in the browser: tri-state per second and success, by keyboard", """\
  arm label demos/ --preset trossen_aloha                 # open the printed URL in a browser
  arm label demos/ --preset trossen_aloha --model models/arm_sim_cnn   # correct the model's suggestions
  arm label demos/ --host 0.0.0.0 --port 8770             # label from another machine (URL carries a token)
  arm label insertion/ --task "insert the peg into the socket"   # the labels files name the task

keys: + or = progressive, 0 or space stagnant, - regressive, arrows move, shift+arrows select a range
(then a label key labels all of it), Enter accepts the model's suggestion, a accepts every interval the
model is sure of, j jumps to the most uncertain unlabelled interval, Backspace clears, s toggles success,
u undoes, n / p next / previous episode. Labels autosave to <bag>.labels.json beside each bag.
With --model the episodes come in `arm queue`'s order (most informative first) and each opens at its
most uncertain interval.
One arm label per folder of bags: a second one over the same folder stops with the first one's pid.""")
    lb.add_argument("paths", nargs="+", metavar="BAG",
                    help="bag directories, .mcap files, LeRobot v3 dataset roots, or folders of them")
    lb.add_argument("--model", default=None,
                    help="prefill the model's predictions as suggestions (default: none; frames at --image-size)")
    lb.add_argument("--sure", type=float, default=0.9, metavar="P",
                    help="with --model: the key a accepts the intervals where every view of the model (MIMO, "
                         "causal, each overlapping window) gives one class at least P (default: 0.9)")
    lb.add_argument("--mode", choices=annotation.MODES, default=annotation.MODES[0],
                    help="with --model: `arm annotate`'s MIMO windows or the live node's causal window (default: mimo)")
    lb.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("W", "H"),
                    help="frame size shown without --model (default: 96 72, `arm train`'s cnn input)")
    lb.add_argument("--host", default=LOCALHOST, help=f"address to listen on (default: {LOCALHOST}, this machine only)")
    lb.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port (default: {DEFAULT_PORT}; 0 = any free port)")
    lb.add_argument("--device", default="cpu", help="with --model: cpu or cuda")
    lb.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    lb.add_argument("--clip-path", default=None, help="override the checkpoint's CLIP path")
    add_task_args(lb)
    add_sampling_args(lb, rate_default=None)
    add_cache_args(lb)
    lb.set_defaults(handler=cmd_label)


def cmd_label(args: argparse.Namespace) -> int:
    from arm_ros.core.atomic import clean_stale_temps
    from arm_ros.core.presets import load_preset
    from arm_ros.io.discover import find_bags
    from arm_ros.labeler.episodes import DEFAULT_IMAGE_SIZE, LabelSession, labels_dest
    from arm_ros.labeler.lock import lock_folders
    from arm_ros.labeler.server import host_names, listen, make_app, serve, url
    from arm_ros.pipeline.cache import clean_cache

    if not 0 < args.sure <= 1:
        raise ArmError(f"--sure: a probability in (0, 1], got {args.sure:g}")
    if args.model and args.image_size:
        raise ArmError("--image-size: with --model the frames are the model's own size; give one or the other")
    tasks = task_choice(args)
    if args.model:
        engine, preset, sampling = setup_inference(args)
    else:
        engine, preset, sampling = None, load_preset(args.preset), sampling_from(args, 1.0)
    sock = listen(args.host, args.port)  # before decoding: a busy port fails at once
    bags = find_bags(args.paths)
    folders = {labels_dest(b).parent for b in bags}
    _make_sidecar_folders(folders)
    locks = lock_folders(folders, url(sock, args.host, None))  # also before decoding
    clean_stale_temps(*folders)  # a killed run's half-written labels; ours to remove now that we hold the folders
    clean_cache(args.cache)
    logging.getLogger("arm_ros.labeler.refused").setLevel(logging.WARNING)  # a refused request is news
    signal.signal(signal.SIGTERM, _exit)  # uvicorn re-raises it once stopped: unwind, so the locks are released
    try:
        session = LabelSession.open(bags or args.paths, preset, sampling,
                                    image_size=tuple(args.image_size or DEFAULT_IMAGE_SIZE),
                                    cache_dir=args.cache, engine=engine, mode=args.mode, tasks=tasks,
                                    sure=args.sure)
        token = secrets.token_urlsafe(16)
        done = sum(e.labelled() for e in session.episodes)
        total = sum(int(e.labelable.sum()) for e in session.episodes)
        print(f"labelling {len(session.episodes)} episode(s), {done}/{total} intervals labelled so far"
              + (f", suggestions from {session.model_id}, most informative first" if engine else ""))
        print(f"open {url(sock, args.host, token)}   (Ctrl+C to stop; labels autosave beside each bag)", flush=True)
        serve(make_app(session, token, host_names(args.host)), sock)
    finally:
        for lock in locks:
            lock.release()
    return 0


def _make_sidecar_folders(folders: set[Path]) -> None:
    """Create the folders labels go to that do not exist yet: a LeRobot dataset's `<root>.episodes/`,
    beside it (io.lerobot_dataset); a bag's labels go beside the bag, in a folder that exists."""
    for folder in sorted(folders):
        try:
            folder.mkdir(exist_ok=True)
        except OSError as exc:
            raise ArmError(f"{folder}: cannot create the folder for the labels ({exc.strerror})") from None


def _exit(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)
