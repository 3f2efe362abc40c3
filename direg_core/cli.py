"""`direg` command line: thin argparse layer over direg_core (each verb calls one function)."""

from __future__ import annotations

import argparse
import gc
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from direg_core.cli_registration import cmd_align, cmd_eval, cmd_register
from direg_core.errors import DiregError


def _config(args: argparse.Namespace) -> Any:
    from direg_core.config_io import load_config, parse_overrides

    return load_config(args.config, parse_overrides(getattr(args, "set", None)))


def _preset_list() -> str:
    from direg_core.errors import ConfigError
    from direg_core.presets import preset_names

    try:
        return ", ".join(preset_names())
    except ConfigError:  # no config folder: load_config says so when one is named
        return "none found"


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        default=None,
        metavar="NAME_OR_FILE",
        help=f"a YAML file or a shipped preset ({_preset_list()}; paper: the paper's radar "
        "setting; default: none, the built-in radar setting; `direg config` prints it)",
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override one option, e.g. --set train.lr=0.05 (repeatable)",
    )


def cmd_train(args: argparse.Namespace) -> int:
    from direg_core.training.distributed import Dist, launch, leave, restart_count

    if args.nproc > 1 and Dist.from_env() is None:  # start the ranks; each runs this verb
        argv = _without(args.argv, "--nproc", "--max-restarts")
        return launch(args.nproc, argv, args.max_restarts)
    from direg_core.sources import training_pairs
    from direg_core.training.trainer import Trainer

    cfg = _config(args)
    if args.mode:
        cfg.train.mode = args.mode
    if args.budget is not None:
        cfg.train.time_budget_s = args.budget * 60.0
    if args.data:
        from direg_core.store.scan_store import is_store

        store = len(args.data) == 1 and is_store(args.data[0])
        cfg.data.source, cfg.data.paths = "store" if store else "bags", [str(p) for p in args.data]
    splits = training_pairs(cfg)
    out = Path(args.out)
    # torchrun restarted the group after a rank failed (--max-restarts): continue the run.
    resume = args.resume or (restart_count() > 0 and (out / "last.pt").is_file())
    trainer = Trainer(
        cfg, splits["train"], splits["val"], out, resume_from=True if resume else None
    )
    result = trainer.fit(progress=True)
    is_main = trainer.is_main
    # Free the DDP wrapper (its reducer holds the process group) while the interpreter is whole,
    # then leave the group: a rank once aborted at exit ("terminate called without an active
    # exception") when gloo's threads were torn down after the group, at interpreter teardown.
    del trainer
    gc.collect()
    leave()
    if is_main:
        print(f"best checkpoint: {result.best_checkpoint}")
    return 0


def _without(argv: list[str], *options: str) -> list[str]:
    """``argv`` less each of ``options`` and its value (``--opt V`` or ``--opt=V``)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in options:
            skip = True
        elif not any(a.startswith(o + "=") for o in options):
            out.append(a)
    return out


def cmd_config(args: argparse.Namespace) -> int:
    from direg_core.config_io import to_yaml

    cfg = _config(args)
    source = f"--config {args.config}" if args.config else "the built-in defaults"
    sets = " ".join(f"--set {s}" for s in args.set or [])
    print(f"# direg configuration: {source}{' ' + sets if sets else ''}")
    print(to_yaml(cfg), end="")
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from direg_core.sim.record import simulate

    cfg = _config(args)
    summary = simulate(cfg, Path(args.out), storage=args.storage, workers=args.workers)
    print(summary)
    return 0


def cmd_index(args: argparse.Namespace) -> int:
    from direg_core.store.index import index_recordings

    cfg = _config(args)
    summary = index_recordings(
        args.recordings, args.out, cfg.data, workers=args.workers, strict=args.strict
    )
    print(summary)
    if args.strict and summary.problems:
        print(
            f"direg index: error: --strict and {summary.problems} recordings or messages "
            f"skipped (see {summary.store / 'report.json'})",
            file=sys.stderr,
        )
        return 2
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from direg_core.demo import run_demo

    cfg = _config(args)
    kwargs = {} if args.budget is None else {"budget_min": args.budget}
    run_demo(cfg, Path(args.out), quick=args.quick, ros=args.ros, **kwargs)
    return 0


def run_play(argv: list[str]) -> int:
    """``direg play ...``: direg_ros's own entry (``ros2 run direg_ros play``), loaded only when
    asked for, so that direg_core never imports ROS otherwise."""
    try:
        from direg_ros.play import main as play_main
    except ImportError as e:
        print(f"direg play: error: needs the ROS 2 Python packages (rclpy): {e}", file=sys.stderr)
        return 2
    return int(play_main(argv) or 0)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every `direg` verb."""
    parser = argparse.ArgumentParser(
        prog="direg",
        description=(
            "Unsupervised point-cloud registration by self-distillation (DiReg): "
            "simulate radar drives, "
            "train without ground truth, register and evaluate."
        ),
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("register", help="register SOURCE to TARGET with a trained checkpoint")
    p.add_argument(
        "source", type=Path, help="cloud .npy (N x D or N x (D + features)), .pcd or .ply"
    )
    p.add_argument("target", type=Path)
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument(
        "--prior",
        type=Path,
        help="4x4 initial guess of T_target_from_source (text); "
        "RANSAC weighs it by the checkpoint's ransac.prior_sigma_m (none: global search)",
    )
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override one of the checkpoint's registration settings (matching.*, ransac.*, "
        "icp.*, registrar.*), e.g. --set registrar.views=3 (repeatable)",
    )
    p.set_defaults(func=cmd_register)

    p = sub.add_parser("eval", help="score a checkpoint or a classical method on PAIRS.csv")
    p.add_argument(
        "--pairs",
        type=Path,
        required=True,
        help="CSV: source,target,T_target_from_source[,prior] (16 numbers row-major)",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--checkpoint", type=Path)
    g.add_argument(
        "--method",
        choices=["fpfh", "prior", "kiss-matcher", "small-gicp"],
        help="a classical method instead of a checkpoint (kiss-matcher, small-gicp: "
        "pip install direg[peers])",
    )
    p.add_argument("--rte", type=float, help="success threshold on RTE (m)")
    p.add_argument("--rre", type=float, help="success threshold on RRE (deg)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", type=Path, help="write per-pair results and the summary here")
    _add_config_args(p)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("train", help="train a model (default mode: unsupervised direg)")
    _add_config_args(p)
    p.add_argument(
        "--data",
        type=Path,
        nargs="*",
        help="a scan store (`direg index`), or bag files or folders (default: config data)",
    )
    p.add_argument("--mode", choices=["direg", "shared", "teacher_aug", "supervised", "sgp"])
    p.add_argument("--budget", type=float, help="time budget in minutes")
    p.add_argument("--out", type=Path, default=Path("runs/train"))
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument(
        "--nproc",
        type=int,
        default=1,
        help="ranks on this machine, started by torchrun (torch.distributed, DDP); "
        "for several machines run torchrun yourself (docs/DISTRIBUTED.md)",
    )
    p.add_argument(
        "--max-restarts",
        type=int,
        default=0,
        help="with --nproc: restart the ranks from OUT/last.pt this often after a failure",
    )
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("simulate", help="simulate a radar world and a fleet's drives as ROS 2 bags")
    _add_config_args(p)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--storage", choices=["mcap", "sqlite3"], default="mcap")
    p.add_argument(
        "--workers", type=int, default=0, help="worker processes (default 0: one per core)"
    )
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser(
        "index",
        help="index recordings (rosbag2 MCAP / sqlite3, rosbag1) into a scan store for training",
    )
    _add_config_args(p)
    p.add_argument("recordings", type=Path, nargs="+", help="bags, or folders holding bags")
    p.add_argument("--out", type=Path, required=True, help="the store's folder (made if new)")
    p.add_argument(
        "--workers", type=int, default=0, help="worker processes (default 0: one per core)"
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="exit 2 if any recording or message is skipped (a recording is then not stored)",
    )
    p.set_defaults(func=cmd_index)

    p = sub.add_parser(
        "align",
        help="register a fleet's drives with a trained model and solve their pose graph "
        "(g2o, GTSAM, TUM trajectories, report)",
    )
    p.add_argument("sources", nargs="+", metavar="STORE_OR_RECORDINGS")
    p.add_argument("--checkpoint", required=True, help="a trained checkpoint (best.pt)")
    p.add_argument("--out", required=True, help="folder for graph.g2o, trajectories/, report.md")
    p.add_argument("--device", default="cpu")
    _add_config_args(p)
    p.set_defaults(func=cmd_align)

    p = sub.add_parser("demo", help="simulate, train direg from scratch, evaluate, write a report")
    _add_config_args(p)
    p.add_argument("--out", type=Path, default=Path("runs/demo"))
    p.add_argument(
        "--budget",
        type=float,
        default=None,
        help="training minutes per trained method (default: direg_core.demo.BUDGET_MIN)",
    )
    p.add_argument("--quick", action="store_true", help="3-minute smoke run")
    p.add_argument("--ros", action="store_true", help="also evaluate through the ROS 2 graph")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser(
        "config",
        help="print the resolved configuration as YAML (exactly what a "
        "run with the same --config / --set uses)",
    )
    _add_config_args(p)
    p.set_defaults(func=cmd_config)

    p = sub.add_parser(
        "play",
        add_help=False,
        help="publish a recording's topics through rclpy (ros2 bag play stand-in; "
        "`direg play --help` lists its options)",
    )
    p.add_argument("args", nargs=argparse.REMAINDER)  # main() hands them to run_play
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `direg`; input errors are printed as one line, exit code 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["play"]:
        return run_play(argv[1:])
    args = build_parser().parse_args(argv)
    args.argv = argv
    try:
        return int(args.func(args) or 0)
    except DiregError as e:
        print(f"direg {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"direg {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
