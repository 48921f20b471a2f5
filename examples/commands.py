"""``raxel example``: run one of the robot-cell pipelines on a simulated scene, against its truth.

``register(cli)`` adds the command (see ``cli.CommandLine``); the pipelines are imported only
when one runs.
"""

from __future__ import annotations

import time
from pathlib import Path

__all__ = ["register", "EXAMPLES"]

#: name -> (module, one-line description)
EXAMPLES = {
    "wire-insertion": ("examples.wire_insertion", "one camera moved 70 mm by the robot: wire end pose and label (Alg. 1-3)"),
    "live-line": ("examples.live_line", "binocular camera under an overhead conductor: RANSAC lines, ranging, rotation, EPnP"),
    "harness-grasp": ("examples.harness_grasp", "three cameras over a bin: keypoints, wrong-view dropping, 6D grasp, width check"),
}


def register(cli) -> None:
    """Add ``example`` to ``cli.commands``."""
    s = cli.commands.add_parser("example", help="run a robot-cell pipeline end to end on a simulated scene (--list)")
    s.add_argument("name", nargs="?", metavar="NAME", help=f"one of: {', '.join(EXAMPLES)}")
    s.add_argument("--list", action="store_true", help="list the examples and exit")
    s.add_argument("-o", "--output", help="output folder (default: raxel-example-NAME)")
    s.add_argument("--seed", type=int, default=0, help="random seed of the simulated scene and noise")
    s.add_argument("--trials", type=int, default=50, help="bin configurations (harness-grasp), 1 to 10000")
    s.set_defaults(func=_cmd_example)


def _cmd_example(args, cli) -> int:
    if args.list:
        for name, (_, text) in EXAMPLES.items():
            print(f"  {name:15s} {text}")
        return 0
    if args.name is None:
        raise ValueError(f"NAME: give one of {', '.join(EXAMPLES)} (or --list)")
    if args.name not in EXAMPLES:
        raise ValueError(f"NAME: unknown example {args.name!r} (examples: {', '.join(EXAMPLES)})")
    if not 1 <= args.trials <= 10000:
        raise ValueError(f"--trials must lie in [1, 10000], got {args.trials}")
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    import importlib

    from rigs.fileio import atomic_dir, check_output_dir, write_json

    out = Path(args.output or f"raxel-example-{args.name}")
    check_output_dir(out)  # before the work starts
    module = importlib.import_module(EXAMPLES[args.name][0])
    t0 = time.perf_counter()
    kwargs = {"trials": args.trials} if args.name == "harness-grasp" else {}
    result = module.run(args.seed, **kwargs)
    rep = module.report(result)
    seconds = time.perf_counter() - t0
    print(f"{args.name} (seed {args.seed}), errors against the simulated truth:")
    for line in module.table(rep):
        print(line)
    with atomic_dir(out) as tmp:
        module.write_overlay(result, tmp / "overlay.png")
        write_json(tmp / "report.json", {"format": "raxel.example-report", "version": 1, "example": args.name,
                                         "seed": args.seed, "seconds": round(seconds, 2), **rep})
    print(f"overlay -> {out / 'overlay.png'}  (report.json beside it; {seconds:.1f} s)")
    return 0
