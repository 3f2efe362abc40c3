"""What the benches share: paths, the config and thread flags, the default world's test pairs and
the registration protocol the accuracy table scores with, small statistics, tables, and the JSON
record every bench writes beside what it prints (``--json``, default ``runs/bench/<name>.json``).

Run the benches as modules from the repository root (``python -m bench.perf.latency ...``), so
``bench`` and ``direg_core`` import without any ``sys.path`` edits. This module imports only the
standard library and numpy at the top; direg_core and torch are imported where they are used.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

if TYPE_CHECKING:
    import torch

    from direg_core.cloud import ScanPair
    from direg_core.config import DiregConfig
    from direg_core.evaluation.evaluate import Method

REPO = Path(__file__).resolve().parents[1]
CONFIG_DIR = REPO / "config"
# The real data sets (3DMatch, Oxford, the HDL-32E scan), beside the repository by default.
SHARED_DATA = Path(os.environ.get("DIREG_SHARED_DATA", REPO.parent / "shared" / "data"))
RUNS = REPO / "runs"
JSON_DIR = RUNS / "bench"

T = TypeVar("T")

# ---------------------------------------------------------------------------------------------
# Command-line helpers

CONFIG_HELP = (
    "YAML config file or preset name under config/ (default: the built-in defaults; "
    "--config paper: the paper's settings, config/paper.yaml)"
)


def add_config_arg(ap: argparse.ArgumentParser, help: str = CONFIG_HELP) -> None:
    """``--config PATH_OR_NAME`` (default None: the built-in defaults); read it with
    ``config_path(args.config)``."""
    ap.add_argument("--config", default=None, metavar="PATH_OR_NAME", help=help)


def add_set_arg(ap: argparse.ArgumentParser, help: str | None = None) -> None:
    """``--set KEY=VALUE`` (repeatable), read with ``direg_core.config_io.parse_overrides``."""
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=help or "override one config option, e.g. --set train.lr=0.05 (repeatable)",
    )


def add_threads_arg(ap: argparse.ArgumentParser, default: int = 1, help: str | None = None) -> None:
    ap.add_argument(
        "--threads",
        type=int,
        default=default,
        help=help or f"torch intra-op threads (default {default})",
    )


def add_json_arg(ap: argparse.ArgumentParser, name: str) -> None:
    """``--json PATH``: where the figures go as JSON (default ``runs/bench/<name>.json``)."""
    default = JSON_DIR / f"{name}.json"
    ap.add_argument(
        "--json",
        type=Path,
        default=default,
        metavar="PATH",
        help=f"also write the figures here as JSON (default {default.relative_to(REPO)})",
    )


def config_path(value: str | Path | None) -> str | Path | None:
    """A ``--config`` value as ``load_config`` takes it: None stays None (the built-in defaults);
    a file or a preset name (``paper``, ``oxford``) is the YAML file it names
    (``direg_core.presets.resolve_config``, which raises ``ConfigError`` naming the presets)."""
    if value is None:
        return None
    try:
        from direg_core.presets import resolve_config
    except ImportError:  # a direg_core without presets: a path, or config/<name>.yaml
        p = Path(value)
        preset = CONFIG_DIR / f"{value}.yaml"
        return preset if not p.is_file() and p.suffix == "" and preset.is_file() else value
    return resolve_config(value)


def config_label(value: str | Path | None) -> str:
    """How a table names the config it ran with."""
    return "built-in defaults" if value is None else str(value)


def load_bench_config(
    value: str | Path | None = None, overrides: dict[str, Any] | None = None
) -> DiregConfig:
    """``load_config`` of a ``--config`` value (None: the built-in defaults)."""
    from direg_core.config_io import load_config

    return load_config(config_path(value), overrides)


def set_threads(n: int) -> int:
    """Cap this process's pools (torch, OpenMP, BLAS) at ``n`` as the product does
    (``direg_core.threads.limit_threads``; ``n <= 0``: leave them, and a trainer splits the cores
    itself); the torch thread count now."""
    import torch

    from direg_core.threads import limit_threads

    if n > 0:
        limit_threads(n)
    return torch.get_num_threads()


# ---------------------------------------------------------------------------------------------
# The JSON record


def _clean(v: Any) -> Any:
    """Plain JSON: NaN / inf as null, numpy and Path values as their Python forms."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    if isinstance(v, np.generic):
        return _clean(v.item())
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, Path):
        return str(v)
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return _clean(dataclasses.asdict(v))
    if v is None or isinstance(v, (bool, int, str)):
        return v
    return str(v)


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def run_direg(*args: str) -> float:
    """``python -m direg_core.cli ARGS...`` from the repository root (raises if it fails); the
    wall time in seconds."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "direg_core.cli", *args], cwd=REPO, check=True)
    return time.perf_counter() - t0


def command_line() -> str:
    """The command that runs this process, as ``python -m bench.<folder>.<script> ARGS``."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    head = (
        ["python", "-m", spec.name] if spec is not None and spec.name else ["python", sys.argv[0]]
    )
    return shlex.join(head + sys.argv[1:])


def run_info() -> dict[str, Any]:
    """Where and how a bench ran: command, git commit, date, threads, CPUs, load."""
    torch_threads: int | None = None
    torch_version: str | None = None
    try:
        import torch

        torch_threads, torch_version = torch.get_num_threads(), str(torch.__version__)
    except ImportError:
        pass
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "command": command_line(),
        "git_commit": _git("rev-parse", "--short", "HEAD"),
        "git_dirty": None if status is None else bool(status),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "torch_threads": torch_threads,
        "torch_version": torch_version,
        "cpu_count": os.cpu_count(),
        "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }


def write_json(args: argparse.Namespace | Path | None, figures: Any, **info: Any) -> Path | None:
    """Write ``{"run": run_info(), "args": ..., **info, "figures": figures}`` as JSON to
    ``args.json`` (``args``: the parsed flags, all recorded, defaults included; or a path), folders
    made; a None path writes nothing. Says where; returns the path."""
    flags = vars(args) if isinstance(args, argparse.Namespace) else None
    path = flags.get("json") if flags is not None else args
    if path is None:
        return None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "run": run_info(),
        **({"args": flags} if flags is not None else {}),
        **info,
        "figures": figures,
    }
    path.write_text(json.dumps(_clean(record), indent=2) + "\n")
    print(f"figures written to {path}", flush=True)
    return path


# ---------------------------------------------------------------------------------------------
# Small statistics and tables


def median_p95(values: Sequence[float]) -> tuple[float, float]:
    a = np.asarray(values, float)
    if a.size == 0:
        return float("nan"), float("nan")
    return float(np.median(a)), float(np.percentile(a, 95))


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A Markdown table of already formatted cells (``format_table`` formats metric rows)."""
    lines = ["| " + " | ".join(map(str, header)) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    return "\n".join(lines)


# The stages of a training step as the trainer times them (key, column name).
TRAIN_STAGES = [
    ("data", "data"),
    ("teacher_net", "teacher fwd"),
    ("teacher_nn", "NN"),
    ("teacher_ransac", "RANSAC"),
    ("student_fwd_loss", "student fwd+loss"),
    ("backward_ema", "backward+EMA"),
]


# ---------------------------------------------------------------------------------------------
# The default world's test pairs and the accuracy table's registration protocol

TABLE_PAIRS = 200  # the test pairs the table (and every option chosen on it) uses

# The registration protocol every row of the table is scored with: the bench config's matching,
# RANSAC, ICP, gates and thresholds, whatever a checkpoint was trained with.
PROTOCOL = ("matching", "ransac", "icp", "registrar", "eval")
# Options in those sections that change no score (how many rival poses RANSAC reports, where
# it runs).
NOT_SCORED = {"ransac": ("num_rivals", "backend")}


def sample_pairs(items: list[T], n: int, seed: int) -> list[T]:
    """``min(n, len(items))`` of ``items``, drawn without replacement with ``seed``, in their order
    (the table's test pairs, the held-out ones, the selection bench's val pairs)."""
    pick = sorted(np.random.default_rng(seed).choice(len(items), min(n, len(items)), replace=False))
    return [items[i] for i in pick]


def test_pairs(
    cfg: DiregConfig, n: int, held_out: bool = False
) -> tuple[dict[str, list[ScanPair]], list[ScanPair]]:
    """(the default world's splits, the ``n`` test pairs every table row is scored on).

    ``held_out``: ``n`` other test pairs instead, disjoint from the table's ``TABLE_PAIRS``, for
    checking that an option chosen on the table holds on pairs nobody chose on.
    """
    from direg_core.io.pairs import mine_pairs
    from direg_core.sources import simulated_scans

    splits = mine_pairs(simulated_scans(cfg), cfg.data.mining)
    test = splits["test"]
    if not held_out:
        return splits, sample_pairs(test, n, seed=0)
    used = set(sample_pairs(list(range(len(test))), TABLE_PAIRS, seed=0))
    return splits, sample_pairs([p for i, p in enumerate(test) if i not in used], n, seed=7)


def rotated_copy(pairs: list[ScanPair], seed: int) -> list[ScanPair]:
    """The same pairs with each source rotated by a random yaw about its sensor origin.

    The prior is left as it was, so it no longer explains the rotation: the network must be
    rotation invariant (what the student's augmentation trains) for RANSAC to find the pose.
    """
    from direg_core.cloud import ScanPair
    from direg_core.transforms import invert, se2

    rng = np.random.default_rng(seed)
    out = []
    for p in pairs:
        R = se2(0.0, 0.0, rng.uniform(-np.pi, np.pi))
        src = dataclasses.replace(p.source, points=p.source.points @ R[:3, :3].T)
        out.append(ScanPair(src, p.target, p.T_prior, p.T_gt @ invert(R), p.name + "/rot"))
    return out


def protocol_model(ckpt: Path, cfg: DiregConfig) -> tuple[DiregConfig, torch.nn.Module]:
    """A checkpoint's config with ``cfg``'s ``PROTOCOL`` sections, and its model: how every
    trained row is registered, whatever protocol the checkpoint was trained with."""
    from direg_core.training.checkpoint import load_model_for_inference

    c, m = load_model_for_inference(ckpt)
    return dataclasses.replace(c, **{k: getattr(cfg, k) for k in PROTOCOL}), m


def protocol_tag(cfg: DiregConfig) -> str:
    """A short tag of ``cfg``'s ``PROTOCOL`` sections, for the score caches."""
    sections = {k: dataclasses.asdict(getattr(cfg, k)) for k in PROTOCOL}
    for k, names in NOT_SCORED.items():
        for name in names:
            sections[k].pop(name)
    return hashlib.sha1(json.dumps(sections, sort_keys=True).encode()).hexdigest()[:8]


def score(ckpt: Path, test: list[ScanPair], test_rot: list[ScanPair], cfg: DiregConfig) -> dict:
    """RR etc. of a checkpoint on the test pairs and their rotated copies, registered with the
    bench config's protocol, not the one the checkpoint was trained with (cached beside it)."""
    from direg_core.evaluation.evaluate import evaluate, icp_refined, learned_method
    from direg_core.evaluation.metrics import ICP_COLUMN
    from direg_core.registrar import Registrar

    tag = protocol_tag(cfg)
    cached = ckpt.parent / f"score_{ckpt.stem}_{len(test)}_{tag}.json"
    stamp = ckpt.stat().st_mtime_ns  # a rewritten checkpoint is scored again
    if cached.is_file():
        old = json.loads(cached.read_text())
        if old.pop("checkpoint_mtime_ns", None) == stamp and ICP_COLUMN in old:
            return old
    c, m = protocol_model(ckpt, cfg)
    reg = Registrar(c, m)
    s, _ = evaluate(learned_method(reg), test, c, "test", progress=False)
    r, _ = evaluate(learned_method(reg), test_rot, c, "rotated", progress=False)
    ci = icp_refined(c)
    s_icp, _ = evaluate(learned_method(Registrar(ci, m)), test, ci, "test + ICP", progress=False)
    out = {**s, "RR rotated": r["RR"], ICP_COLUMN: s_icp["RR"]}
    cached.write_text(json.dumps({**out, "checkpoint_mtime_ns": stamp}, indent=2, default=float))
    return out


def network_method(cfg: DiregConfig, model: torch.nn.Module) -> Method:
    """A network + RANSAC through the Registrar on CPU, as the real-data benches score one."""
    from direg_core.evaluation.evaluate import learned_method
    from direg_core.registrar import Registrar

    return learned_method(Registrar(cfg, model.eval(), "cpu"))


def checkpoint_step(ckpt: Path) -> int | None:
    """The training step a checkpoint holds (accuracy figures name it); None if unreadable."""
    from direg_core.errors import DiregError
    from direg_core.training.checkpoint import load_checkpoint

    try:
        return load_checkpoint(ckpt).step
    except DiregError:
        return None


def finished_run(run: Path, steps: int, train_args: Sequence[str] = ()) -> bool:
    """Whether ``run/last.pt`` holds ``steps`` steps of the network that ``direg train
    *train_args`` builds today. A run left by other defaults (the network widths changed on
    2026-12-20) is trained again rather than scored as this one."""
    from direg_core.config_io import load_config, parse_overrides
    from direg_core.errors import DiregError
    from direg_core.training.checkpoint import load_checkpoint

    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("--config")
    ap.add_argument("--set", action="append")
    known, _ = ap.parse_known_args(list(train_args))
    try:
        ckpt = load_checkpoint(run / "last.pt")
    except DiregError:  # missing or unreadable: train it
        return False
    model = load_config(known.config, parse_overrides(known.set)).model
    return ckpt.step == steps and ckpt.config.model == model
