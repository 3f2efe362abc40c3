"""``direg train --nproc N`` as a supervised child process group, for a caller that runs training
beside other work (trainer_node's offline mode with ``nproc`` > 1) and watches its checkpoints.

The child is the CLI itself, so it trains exactly as ``direg train`` does: torchrun ranks, DDP,
rank 0 writing ``OUT/last.pt`` each ``train.checkpoint_every_steps``, ``--max-restarts`` from the
last checkpoint. It gets the caller's whole config as a file (``OUT/child_config.yaml``), runs in
its own session (so a stop reaches torchrun and every rank) and writes its output to
``OUT/train.log``. A stop is SIGINT to the group: every rank finishes its step, rank 0 saves
``last.pt`` and all exit; a later ``start(resume=True)`` continues from it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from direg_core.config import DiregConfig
from direg_core.config_io import to_yaml
from direg_core.training.checkpoint import load_checkpoint

STOP_TIMEOUT_S = 120.0  # a step and a checkpoint write; then the group is killed


@dataclass
class CheckpointSeen:
    """A ``last.pt`` the child wrote: its step and the run's planned total."""

    step: int
    total_steps: int


class TrainingProcess:
    """``direg train --config OUT/child_config.yaml --data DATA... --out OUT --nproc N``.

    ``start`` / ``stop`` / ``returncode`` manage the group; ``new_checkpoint`` reports a
    ``last.pt`` written since the previous call (None: none new).
    """

    def __init__(
        self,
        cfg: DiregConfig,
        data: Sequence[str],
        out_dir: Path,
        nproc: int,
        max_restarts: int = 0,
    ) -> None:
        self.cfg, self.data, self.out_dir = cfg, [str(d) for d in data], Path(out_dir)
        self.nproc, self.max_restarts = int(nproc), int(max_restarts)
        self.proc: subprocess.Popen | None = None
        self._seen_mtime = self._mtime()

    @property
    def log_path(self) -> Path:
        return self.out_dir / "train.log"

    def command(self, resume: bool) -> list[str]:
        """The child's command line."""
        cmd = [sys.executable, "-m", "direg_core.cli", "train"]
        cmd += ["--config", str(self.out_dir / "child_config.yaml"), "--out", str(self.out_dir)]
        cmd += ["--nproc", str(self.nproc), "--max-restarts", str(self.max_restarts)]
        if self.data:
            cmd += ["--data", *self.data]
        return cmd + (["--resume"] if resume else [])

    def start(self, resume: bool) -> None:
        """Start the group (``resume``: from ``OUT/last.pt``)."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / "child_config.yaml").write_text(to_yaml(self.cfg))
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(
                self.command(resume),
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        """The last group's exit status (None: never started, or still running)."""
        return None if self.proc is None else self.proc.poll()

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        """SIGINT to the group (each rank finishes its step, rank 0 saves ``last.pt``); SIGKILL
        after ``timeout_s``. Returns the exit status (None: was not running)."""
        if not self.running:
            return self.returncode
        assert self.proc is not None
        pgid = os.getpgid(self.proc.pid)
        os.killpg(pgid, signal.SIGINT)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(pgid, signal.SIGKILL)
            return self.proc.wait()

    def new_checkpoint(self) -> CheckpointSeen | None:
        """The ``last.pt`` written since the last call, if any (it is replaced atomically, so a
        changed mtime is a whole new file)."""
        mtime = self._mtime()
        if mtime is None or mtime == self._seen_mtime:
            return None
        self._seen_mtime = mtime
        ck = load_checkpoint(self.out_dir / "last.pt")
        return CheckpointSeen(ck.step, int(ck.trainer_state.get("total_steps", 0)))

    def log_tail(self, lines: int = 15) -> str:
        """What went wrong, from ``OUT/train.log``: the ranks' own error lines (``direg train:
        error: ...``, each once; torchrun's failure report around them names no cause), else
        the log's last ``lines`` lines."""
        if not self.log_path.is_file():
            return ""
        # tqdm redraws with carriage returns: each redraw is a line of its own here.
        text = self.log_path.read_text(errors="replace").replace("\r", "\n")
        kept = [ln for ln in text.splitlines() if ln.strip()]
        errors = list(
            dict.fromkeys(ln for ln in kept if ln.startswith("direg ") and "error:" in ln)
        )
        return "\n".join(errors or kept[-lines:])

    def _mtime(self) -> int | None:
        last = self.out_dir / "last.pt"
        return last.stat().st_mtime_ns if last.is_file() else None
