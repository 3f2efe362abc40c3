"""`direg` CLI contracts: register and eval on files a user would have, clear errors on bad input."""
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
    csv = write_pairs_csv(tmp_path / "pairs.csv", [PairEntry(src, tgt, T, None),
                                                   PairEntry(src, tgt, T, T)])
    out_json = tmp_path / "prior.json"
    assert main(["eval", "--pairs", str(csv), "--method", "prior", "--json", str(out_json)]) == 0
    res = json.loads(out_json.read_text())
    # the second row's prior is the GT itself: the prior alone registers exactly that one
    assert res["summary"]["RR"] == pytest.approx(0.5) and len(res["pairs"]) == 2
    assert main(["eval", "--pairs", str(csv), "--checkpoint", str(checkpoint), "--rte", "2",
                 "--rre", "5"]) == 0
    assert "RR (%)" in capsys.readouterr().out


def test_eval_without_a_method_is_an_error(tmp_path, capsys) -> None:
    assert main(["eval", "--pairs", str(tmp_path / "p.csv")]) == 2
    assert "--checkpoint" in capsys.readouterr().err
