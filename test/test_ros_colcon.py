"""Packaging: colcon builds the package into a fresh workspace, the ament index finds it there,
and ``lib/direg_ros/register_node --help`` runs from that install (what ``ros2 run`` does)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE_FILES = [
    "package.xml",
    "setup.py",
    "setup.cfg",
    "resource",
    "direg_ros",
    "direg_core",
    "config",
    "launch",
]


def _colcon() -> str:
    exe = Path(sys.executable).parent / "colcon"
    if not exe.exists():
        pytest.skip("colcon is not installed in this environment (colcon-common-extensions)")
    return str(exe)


@pytest.fixture(scope="module")
def install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    ws = tmp_path_factory.mktemp("colcon_ws")
    src = ws / "src" / "direg_ros"
    src.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in PACKAGE_FILES:
        p = REPO / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=ignore)
        elif p.exists():
            shutil.copy2(p, src / name)
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}")
    out = subprocess.run(
        [
            _colcon(),
            "--log-base",
            str(ws / "log"),
            "build",
            "--base-paths",
            str(ws / "src"),
            "--build-base",
            str(ws / "build"),
            "--install-base",
            str(ws / "install"),
            "--event-handlers",
            "console_direct-",
        ],
        cwd=ws,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, f"colcon build failed:\n{out.stdout}\n{out.stderr}"
    return ws / "install"


def _install_env(install: Path) -> dict[str, str]:
    """What sourcing install/setup.sh would add: the package prefix and its Python path."""
    prefix = install / "direg_ros"
    site = next(prefix.glob("lib/python3*/site-packages"))
    env = dict(os.environ)
    env["AMENT_PREFIX_PATH"] = f"{prefix}:{env.get('AMENT_PREFIX_PATH', '')}".rstrip(":")
    env["PYTHONPATH"] = f"{site}:{env.get('PYTHONPATH', '')}".rstrip(":")
    return env


def test_ament_index_finds_the_install(install: Path) -> None:
    env = _install_env(install)
    code = (
        "from ament_index_python.packages import get_package_prefix as p, "
        "get_package_share_directory as s\n"
        "import direg_ros\n"
        "print(p('direg_ros')); print(s('direg_ros')); print(direg_ros.__file__)"
    )
    # cwd outside the source tree: `python -c` puts the cwd first on sys.path.
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=install,
    )
    assert out.returncode == 0, out.stderr
    prefix, share, module = out.stdout.split()
    assert Path(prefix) == install / "direg_ros"
    # The installed module, not the source tree's editable install, is what runs.
    assert Path(module).is_relative_to(install)
    for f in [
        "config/register_node.yaml",
        "config/trainer_node.yaml",
        "config/paper.yaml",
        "config/register_node_odometry.yaml",
        "launch/direg_replay.launch.py",
        "package.xml",
    ]:
        assert (Path(share) / f).is_file(), f"share/direg_ros/{f} is not installed"


def test_register_node_help_runs_like_ros2_run(install: Path) -> None:
    env = _install_env(install)
    exe = install / "direg_ros" / "lib" / "direg_ros" / "register_node"
    assert os.access(exe, os.X_OK), f"{exe} is not an executable"
    out = subprocess.run(
        [str(exe), "--help"], env=env, capture_output=True, text=True, timeout=60, cwd=install
    )
    assert out.returncode == 0, out.stderr
    assert "pairing" in out.stdout and "checkpoint" in out.stdout
    for name in ("trainer_node", "play"):
        assert (install / "direg_ros" / "lib" / "direg_ros" / name).exists()


def test_installed_direg_trains_with_the_product_defaults(install: Path) -> None:
    """The bug this guards: an installed ``direg`` looked for config/radar.yaml beside the
    source tree, found nothing and trained with other values, silently. The defaults now live in
    the schema, and the presets are found in the install's share/direg_ros/config."""
    env = _install_env(install)
    exe = install / "direg_ros" / "lib" / "direg_ros" / "direg"
    code = (
        "import direg_core.presets as p, direg_core.config as c; "
        "from direg_ros.trainer_node import config_from_params; "
        "from direg_ros.params import TrainerNodeParams as P; "
        "print(p.config_dir()); print(config_from_params(P(), 'cpu') == c.DiregConfig()); "
        "print(config_from_params(P(config='paper'), 'cpu').ransac.prior_sigma_m)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        cwd=install,
    )
    assert out.returncode == 0, out.stderr
    share, node_defaults, paper_sigma = out.stdout.split()
    assert Path(share) == install / "direg_ros" / "share" / "direg_ros" / "config"
    assert node_defaults == "True" and float(paper_sigma) == 0.0  # trainer_node: config "" / paper
    dumped = subprocess.run(
        [str(exe), "config"], env=env, capture_output=True, text=True, timeout=120, cwd=install
    )
    assert dumped.returncode == 0, dumped.stderr
    from direg_core.config import DiregConfig
    from direg_core.config_io import to_yaml

    assert dumped.stdout.split("\n", 1)[1] == to_yaml(DiregConfig())
    paper = subprocess.run(
        [str(exe), "config", "--config", "paper"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        cwd=install,
    )
    assert paper.returncode == 0 and "prior_sigma_m: 0.0" in paper.stdout, paper.stderr
    missing = subprocess.run(
        [str(exe), "config", "--config", "radar"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        cwd=install,
    )
    assert missing.returncode == 2 and "paper" in missing.stderr  # an error, never a fallback


def test_package_xml_lists_runtime_dependencies() -> None:
    root = ET.parse(REPO / "package.xml").getroot()
    deps = {e.text for e in root.iter("exec_depend")}
    need = {
        "rclpy",
        "sensor_msgs",
        "geometry_msgs",
        "nav_msgs",
        "visualization_msgs",
        "diagnostic_msgs",
        "std_msgs",
        "std_srvs",
        "tf2_ros_py",
        "rosgraph_msgs",
        "python3-numpy",
    }
    assert need <= deps, f"package.xml lacks exec_depend {sorted(need - deps)}"
    assert root.find("export/build_type").text == "ament_python"


def test_launch_file_compiles_and_builds_where_launch_ros_exists() -> None:
    import importlib.util
    import py_compile

    path = REPO / "launch" / "direg_replay.launch.py"
    py_compile.compile(str(path), doraise=True)
    if importlib.util.find_spec("launch_ros") is None:
        pytest.skip("launch_ros is not installed here (a full ROS install has it)")
    spec = importlib.util.spec_from_file_location("direg_replay_launch", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.generate_launch_description().entities
