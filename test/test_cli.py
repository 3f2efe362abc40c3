"""`direg` CLI contracts: register and eval on a user's files, clear errors on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from ros_support import landmark_world, synthetic_scan, write_untrained_checkpoint

from direg_core.cli import main
from direg_core.io.files import PairEntry, write_pairs_csv
from direg_core.transforms import invert, se2


@pytest.fixture
def pair_files(tmp_path: Path) -> tuple[Path, Path, np.ndarray]:
    """Two scans of one landmark world as N x (2 + rcs) .npy files and their true pose."""
    world = landmark_world()
    T_map_src, T_map_tgt = se2(10.0, 2.0, 0.1), se2(13.0, 1.0, 0.05)
    src = synthetic_scan(world, T_map_src, stamp_ns=1, seed=1)
    tgt = synthetic_scan(world, T_map_tgt, stamp_ns=2, seed=2)
    for name, s in (("src", src), ("tgt", tgt)):
        np.save(tmp_path / f"{name}.npy", np.hstack([s.points[:, :2], s.features[:, :1]]))
    return tmp_path / "src.npy", tmp_path / "tgt.npy", invert(T_map_tgt) @ T_map_src


@pytest.fixture
def checkpoint(tmp_path: Path) -> Path:
    return write_untrained_checkpoint(tmp_path / "model.pt", step=0)


def test_register_prints_a_rigid_pose_and_json(pair_files, checkpoint, capsys) -> None:
    src, tgt, _ = pair_files
    assert main(["register", str(src), str(tgt), "--checkpoint", str(checkpoint), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    T = np.asarray(out["T_target_from_source"])
    assert T.shape == (4, 4) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert out["num_correspondences"] > 0 and 0.0 <= out["inlier_ratio"] <= 1.0
    assert out["ambiguity"] is None or 0.0 <= out["ambiguity"] <= 1.0
    assert main(["register", str(src), str(tgt), "--checkpoint", str(checkpoint)]) == 0
    assert "T_target_from_source =" in capsys.readouterr().out


def test_register_names_the_expected_columns(tmp_path, pair_files, checkpoint, capsys) -> None:
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((50, 5)))
    assert main(["register", str(bad), str(pair_files[1]), "--checkpoint", str(checkpoint)]) == 2
    err = capsys.readouterr().err
    assert "bad.npy" in err and "5 columns" in err and "rcs" in err


def test_register_missing_checkpoint_is_one_clear_line(pair_files, tmp_path, capsys) -> None:
    src, tgt, _ = pair_files
    assert main(["register", str(src), str(tgt), "--checkpoint", str(tmp_path / "nope.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert "nope.pt" in err and "Traceback" not in err and len(err.splitlines()) == 1


def test_eval_prior_and_checkpoint_on_a_pairs_csv(pair_files, checkpoint, tmp_path, capsys) -> None:
    src, tgt, T = pair_files
    csv = write_pairs_csv(
        tmp_path / "pairs.csv", [PairEntry(src, tgt, T, None), PairEntry(src, tgt, T, T)]
    )
    out_json = tmp_path / "prior.json"
    assert main(["eval", "--pairs", str(csv), "--method", "prior", "--json", str(out_json)]) == 0
    res = json.loads(out_json.read_text())
    # the second row's prior is the GT itself: the prior alone registers exactly that one
    assert res["summary"]["RR"] == pytest.approx(0.5) and len(res["pairs"]) == 2
    assert (
        main(
            [
                "eval",
                "--pairs",
                str(csv),
                "--checkpoint",
                str(checkpoint),
                "--rte",
                "2",
                "--rre",
                "5",
            ]
        )
        == 0
    )
    assert "RR (%)" in capsys.readouterr().out


def test_eval_without_a_method_is_an_error(tmp_path, capsys) -> None:
    assert main(["eval", "--pairs", str(tmp_path / "p.csv")]) == 2
    assert "--checkpoint" in capsys.readouterr().err


def _room(rng: np.random.Generator, n: int = 2000) -> np.ndarray:
    """Points on the walls, floor and ceiling of a 4 x 3 x 2.5 m room (a 3DMatch-like fragment)."""
    pts = rng.uniform([0, 0, 0], [4, 3, 2.5], (n, 3))
    face = rng.integers(0, 6, n)
    for k, (axis, value) in enumerate([(0, 0), (0, 4), (1, 0), (1, 3), (2, 0), (2, 2.5)]):
        pts[face == k, axis] = value
    return pts


def test_eval_refuses_3d_clouds_under_the_2d_radar_setting(tmp_path, capsys) -> None:
    # The bug this guards: 3DMatch fragments run through the 2-D defaults (z dropped, 0.5 m
    # voxels) printed a table of garbage (FPFH 0 % RR, RRE 120 deg) without a word of warning.
    from direg_core.cloud import Scan
    from direg_core.io.files import save_cloud

    rng = np.random.default_rng(0)
    for name in ("a", "b"):  # .ply, as 3DMatch ships its fragments
        pts = _room(rng)
        save_cloud(
            tmp_path / f"{name}.ply",
            Scan(points=pts, features=np.zeros((len(pts), 1), np.float32), feature_names=("rcs",)),
        )
    csv = write_pairs_csv(
        tmp_path / "pairs.csv", [PairEntry(tmp_path / "a.ply", tmp_path / "b.ply", np.eye(4), None)]
    )
    assert main(["eval", "--pairs", str(csv), "--method", "fpfh"]) == 2
    err = capsys.readouterr().err
    assert "a.ply" in err and "3-D" in err and "voxel.dim 2" in err and "--config 3dmatch" in err
    assert err.count("\n") == 1  # one line, no traceback


def test_eval_refuses_a_3d_npy_whose_z_would_be_read_as_rcs(tmp_path, capsys) -> None:
    # An N x 3 .npy is x, y, rcs under the radar setting: a 3DMatch fragment saved so (x, y, z)
    # becomes a flat, absurdly dense "radar scan". Its density gives it away.
    rng = np.random.default_rng(0)
    for name in ("a", "b"):
        np.save(tmp_path / f"{name}.npy", _room(rng, 20000))
    csv = write_pairs_csv(
        tmp_path / "pairs.csv", [PairEntry(tmp_path / "a.npy", tmp_path / "b.npy", np.eye(4), None)]
    )
    assert main(["eval", "--pairs", str(csv), "--method", "fpfh"]) == 2
    err = capsys.readouterr().err
    assert "points per 0.5 m cell" in err and "--config 3dmatch" in err


def test_register_refuses_planar_clouds_with_a_3d_checkpoint(pair_files, tmp_path, capsys) -> None:
    from direg_core.config_io import load_config

    cfg = load_config("3dmatch")
    cfg.model.encoder_channels, cfg.model.decoder_channels = [4, 8, 8, 8], [8, 8, 8, 8]
    ckpt = write_untrained_checkpoint(tmp_path / "m3.pt", step=0, cfg=cfg)
    src, tgt, _ = pair_files  # N x (x, y, rcs): read as x, y, z with no features, z = rcs
    flat = tmp_path / "flat.npy"
    np.save(flat, np.hstack([np.load(src)[:, :2], np.zeros((len(np.load(src)), 1))]))
    assert main(["register", str(flat), str(flat), "--checkpoint", str(ckpt)]) == 2
    err = capsys.readouterr().err
    assert "planar" in err and "voxel.dim 3" in err


def test_config_prints_what_a_run_uses_and_reads_back(tmp_path, capsys) -> None:
    from direg_core.config import DiregConfig
    from direg_core.config_io import load_config

    assert main(["config"]) == 0
    out = capsys.readouterr().out
    f = tmp_path / "dumped.yaml"
    f.write_text(out)
    assert load_config(f) == DiregConfig()  # the defaults, nothing else
    assert main(["config", "--config", "paper", "--set", "train.lr=0.05"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("# direg configuration: --config paper --set train.lr=0.05")
    f.write_text(out)
    assert load_config(f) == load_config("paper", {"train": {"lr": 0.05}})


def test_an_unknown_preset_is_one_clear_line(capsys) -> None:
    assert main(["config", "--config", "radar"]) == 2
    err = capsys.readouterr().err
    assert "radar" in err and "paper" in err and err.count("\n") == 1


def test_the_cli_imports_no_ros_until_a_ros_verb_runs() -> None:
    import subprocess
    import sys

    code = (
        "import sys; from direg_core.cli import build_parser; build_parser()\n"
        "import direg_core.demo, direg_core.registrar, direg_core.training.trainer\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('rclpy', 'direg_ros', 'rosidl_runtime_py')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.strip() == "[]"


def test_ctrl_c_stops_default_training_promptly_and_leaves_a_checkpoint(tmp_path) -> None:
    """`direg train` as a user starts it (default threads: student + labeller process), then
    Ctrl-C, which a terminal sends to the whole process group. It used to take ~50 s (steps of
    12 s on oversubscribed cores); now it finishes the step, writes last.pt and exits 130."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    small = [
        "--set",
        "sim.world.city_grid=2",
        "--set",
        "sim.world.rural_length=400.0",
        "--set",
        "sim.world.highway_length=600.0",
        "--set",
        "sim.fleet.num_drives=3",
        "--set",
        "sim.fleet.num_cars=2",
    ]
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "direg_core.cli",
            "train",
            "--out",
            str(out),
            "--budget",
            "10",
            *small,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env=env,
    )
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            log = out / "metrics.jsonl"  # the first validation is written before step 1
            if log.is_file() and '"kind": "val"' in log.read_text():
                break
            time.sleep(0.5)
        time.sleep(3.0)  # mid-training, with the labeller process running
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        stopped_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    print(f"Ctrl-C to exit: {stopped_s:.1f} s")
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err and (out / "last.pt").is_file()


def test_a_checkpoints_registration_settings_take_set_and_refuse_the_rest(
    pair_files, checkpoint, tmp_path, capsys
) -> None:
    src, tgt, T = pair_files
    base = ["register", str(src), str(tgt), "--checkpoint", str(checkpoint), "--json"]
    assert main([*base, "--set", "registrar.min_inliers=100000"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert not out["ok"] and "registrar.min_inliers 100000" in out["reason"]
    # a key of the network or of training would be ignored: refused by name
    assert main([*base, "--set", "model.out_channels=8"]) == 2
    err = capsys.readouterr().err
    assert "model.*" in err and "registrar.*" in err and "Traceback" not in err
    csv = write_pairs_csv(tmp_path / "pairs.csv", [PairEntry(src, tgt, T, T)])
    ev = ["eval", "--pairs", str(csv), "--checkpoint", str(checkpoint)]
    assert main([*ev, "--set", "registrar.views=2", "--json", str(tmp_path / "e.json")]) == 0
    assert main([*ev, "--set", "train.lr=0.1"]) == 2
    assert "train.*" in capsys.readouterr().err
    assert main([*ev, "--config", "paper"]) == 2
    assert "--config does not apply" in capsys.readouterr().err
