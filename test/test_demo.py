"""`direg demo` end to end on a small world: report, figures and model, resumable, every row."""

from __future__ import annotations

import json
from pathlib import Path

from direg_core.config import DiregConfig
from direg_core.demo import TRAINED, run_demo
from direg_core.evaluation.metrics import ICP_COLUMN


def _small_world() -> DiregConfig:
    cfg = DiregConfig()
    w, f = cfg.sim.world, cfg.sim.fleet
    w.city_grid, w.rural_length, w.highway_length = 2, 400.0, 600.0  # the simulator's minimum
    f.num_drives, f.num_cars = 3, 2
    cfg.train.batch_size, cfg.train.val_every_steps = 2, 5
    return cfg


def test_demo_writes_report_figures_and_model_and_resumes(tmp_path: Path, capsys) -> None:
    out = tmp_path / "demo"
    report = run_demo(_small_world(), out, budget_min=0.05, test_pairs=8, val_pairs=4)
    text = report.read_text()
    for name in ("GNSS prior", "GNSS prior + ICP", "FPFH + RANSAC", "untrained net", *TRAINED):
        assert f"| {name}" in text, f"row {name} missing from the report"
    assert "RR +ICP (%)" in text
    for png in ("fmr_bootstrap.png", "tracks.png", "examples.png", "data/world.png"):
        assert (out / png).stat().st_size > 1000, png
    assert (out / "direg_model.pt").is_file()
    rows = json.loads((out / "results.json").read_text())
    assert ICP_COLUMN in rows["direg"] and ICP_COLUMN not in rows["GNSS prior"]
    capsys.readouterr()
    run_demo(_small_world(), out, budget_min=0.05, test_pairs=8, val_pairs=4)  # all stages done
    said = capsys.readouterr().out
    assert "already simulated" in said and all(f"{m}: already trained" in said for m in TRAINED)


def test_odometry_errors_name_keyframes_without_poses() -> None:
    import numpy as np
    import pytest

    from direg_core.cloud import Scan
    from direg_core.errors import DiregInputError
    from direg_core.evaluation.odometry import odometry_errors

    keys = [Scan(points=np.zeros((3, 3)), drive="d", index=4)]
    with pytest.raises(DiregInputError, match=r"1 lack one \(first: d:4\)"):
        odometry_errors(None, keys)  # type: ignore[arg-type]
