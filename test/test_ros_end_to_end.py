"""End to end over real DDS: a simulated drive, a model trained without ground truth in this test
session, the drive replayed by `direg play` into register_node, relative poses scored against GT.

RR (0.5 m, 1 deg) over consecutive scans is printed and asserted >= 80 %, and above the RR of the
same replay with an untrained network. The training is ``DIREG_E2E_STEPS`` steps (default 5,000),
not a time: the assertion then sees the same training on a slow machine as on a fast one (5,000
steps took 600 s on 2 cores), and ``DIREG_E2E_TRAIN_S`` (default 1,800 s) only caps it. The run is
long (~12 min on 2 cores: the simulation, the training and two replays); CI runs it with the rest.
``DIREG_E2E=0`` skips it (a quick local loop); ``DIREG_E2E_CHECKPOINT=CKPT`` skips the training.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ros_support import REPO, NodeProcess, RosHarness, ros, wait_until, write_untrained_checkpoint  # noqa: F401

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(3600)]
RR_MIN = 0.80
if os.environ.get("DIREG_E2E") == "0":
    pytestmark.append(pytest.mark.skip(reason="DIREG_E2E=0: the ~13-min end-to-end run is skipped"))


def _small_world_config():
    from direg_core.config_io import load_config

    cfg = load_config()  # the radar setting the package ships: the built-in defaults
    w, f = cfg.sim.world, cfg.sim.fleet
    w.city_grid, w.rural_length, w.highway_length = 2, 400.0, 600.0  # the simulator's minimum
    f.num_drives, f.num_cars = 3, 2
    return cfg


def _train(cfg, bags: list[Path], out: Path, steps: int, cap_s: float) -> Path:
    """Unsupervised DiReg training on the drives (no GT read): ``steps`` steps, unless ``cap_s``
    seconds run out first (a machine far slower than 2 cores)."""
    from direg_core.io.bags import read_scans
    from direg_core.io.pairs import mine_pairs
    from direg_core.training.trainer import Trainer

    cfg.train.max_steps = steps
    cfg.train.time_budget_s = cap_s
    cfg.train.batch_size = 4
    cfg.train.val_every_steps, cfg.train.val_pairs = 50, 16
    cfg.data.mining.within_drive_gaps = [1, 2]
    cfg.data.mining.split_fractions = [1.0, 0.2, 0.0]
    splits = mine_pairs(read_scans(bags, cfg.data), cfg.data.mining)
    res = Trainer(cfg, splits["train"], splits["val"], out).fit(progress=False)
    print(f"trained {res.steps} steps in {res.elapsed_s:.0f} s, best val FMR {res.best_fmr}")
    return res.best_checkpoint or res.last_checkpoint


def _replay_score(ros: RosHarness, ckpt: str, drive: Path, scans: list, cfg, log: Path) -> dict:
    """Replay ``drive`` into a register_node running ``ckpt``; score its poses on consecutive
    scans."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped

    from direg_ros.evaluation import odometry_parameters_file, replay_node_params, score_consecutive
    from direg_ros.messages import diagnostic_values, matrix_from_pose

    # The README's odometry recipe file, as a user runs it, plus the replay's own settings.
    node = NodeProcess(
        "direg_ros.register_node",
        replay_node_params(ckpt, drive, cfg.data, scans[0].frame_id or "radar"),
        log,
        remaps=["points:=/radar/points", "initial_guess:=/gnss/odom"],
        params_file=odometry_parameters_file(),
    )
    try:
        poses = ros.collect(PoseWithCovarianceStamped, "/register_node/relative_pose")
        diags = ros.collect(
            DiagnosticArray,
            "/diagnostics",
            transform=lambda m: (
                diagnostic_values(m) if m.status and "registration" in m.status[0].name else None
            ),
        )
        ros.wait_publishers("/register_node/relative_pose", timeout=60)
        t0 = time.monotonic()
        play = subprocess.run(
            [
                sys.executable,
                "-m",
                "direg_core.cli",
                "play",
                str(drive),
                "--rate",
                "2",
                "--wait-for",
                "/radar/points",
                "/gnss/odom",
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=900,
        )
        assert play.returncode == 0, play.stdout + play.stderr

        def processed() -> int:
            d = next((d for d in reversed(diags) if d), {})
            return int(d.get("registrations_ok", 0)) + int(d.get("registrations_failed", 0))

        wait_until(
            lambda: processed() >= len(scans) - 1 or not node.alive(),
            300,
            "every replayed scan registered or failed",
            poll=0.5,
        )
        time.sleep(2.0)
        wall = time.monotonic() - t0
    finally:
        node.stop()
    by_stamp = {
        p.header.stamp.sec * 10**9 + p.header.stamp.nanosec: matrix_from_pose(p.pose.pose)
        for p in poses
    }
    # keyframe every scan, reset after every failure: each pose is relative to the scan before
    return {**score_consecutive(scans, by_stamp, cfg.eval), "poses": len(poses), "wall_s": wall}


def test_replayed_drive_registration_recall(ros: RosHarness, tmp_path: Path) -> None:
    from direg_core.io.bags import read_scans
    from direg_core.sim.record import simulate

    cfg = _small_world_config()
    simulate(cfg, tmp_path / "sim")
    bags = sorted(p.parent for p in (tmp_path / "sim").glob("*/metadata.yaml"))
    ckpt = os.environ.get("DIREG_E2E_CHECKPOINT")
    if not ckpt:
        steps = int(os.environ.get("DIREG_E2E_STEPS", "5000"))
        cap_s = float(os.environ.get("DIREG_E2E_TRAIN_S", "1800"))
        ckpt = str(_train(cfg, bags, tmp_path / "run", steps, cap_s))
    drive = bags[0]
    scans = read_scans([drive])  # GT for scoring only
    trained = _replay_score(ros, ckpt, drive, scans, cfg, tmp_path / "node.log")
    # The same replay with an untrained network (random initialisation, the trainer's seed): what
    # the training added over the gate and ICP alone.
    untrained_ckpt = write_untrained_checkpoint(
        tmp_path / "untrained.pt", 0, seed=cfg.train.seed, cfg=cfg
    )
    untrained = _replay_score(
        ros, str(untrained_ckpt), drive, scans, cfg, tmp_path / "node_untrained.log"
    )
    for name, s in (("trained", trained), ("untrained", untrained)):
        print(
            f"\nend to end over DDS, {name} model: {drive.name}, {int(s['n'])} consecutive pairs, "
            f"{s['poses']} poses in {s['wall_s']:.0f} s: RR(0.5 m, 1 deg) = {s['RR']:.3f}, median "
            f"RTE {s['RTE_median']:.3f} m, median RRE {s['RRE_median']:.3f} deg"
        )
    assert trained["RR"] >= RR_MIN, f"RR {trained['RR']:.3f} < {RR_MIN}"
    assert trained["RR"] > untrained["RR"], "training did not improve on the untrained network"
