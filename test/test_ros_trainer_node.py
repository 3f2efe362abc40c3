"""trainer_node over real DDS: offline training on bags writes step-numbered checkpoints and
publishes them on ~/checkpoint (transient local), resumes after a crash from the newest, and
answers pause / save_now / resume."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest
from ros_support import NodeProcess, RosHarness, ros, wait_until, write_synthetic_drive_bags  # noqa: F401

pytestmark = pytest.mark.ros
NODE = "/trainer_node"
# Tiny run: a small network and batch so that a step takes well under a second on 2 cores.
OVERRIDES = [
    "train.batch_size=2",
    "train.val_pairs=4",
    "train.num_pos_per_batch=128",
    "train.num_neg_per_batch=64",
    "model.encoder_channels=[8,16,16,16]",
    "model.decoder_channels=[16,16,16,16]",
    "model.out_channels=16",
    "ransac.iterations=200",
    "data.mining.within_drive_gaps=[1]",
    "data.mining.tile_size=10000",
    "data.mining.split_fractions=[1,0,0]",
    "train.num_threads=1",
]


# Steps of the pause / resume test's run.
STEPS = 120


def _params(bags: list[Path], out: Path, max_steps: int) -> dict:
    return {
        "mode": "offline",
        "bags": [str(b) for b in bags],
        "out_dir": str(out),
        "checkpoint_every_steps": 2,
        "max_steps": max_steps,
        "overrides": OVERRIDES,
        "diagnostics_period_s": 0.2,
    }


def test_checkpoints_published_resumed_and_controlled(ros: RosHarness, tmp_path: Path) -> None:
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from direg_core.training.checkpoint import load_checkpoint
    from direg_ros.qos import latched_qos

    bags = write_synthetic_drive_bags(tmp_path / "bags", drives=2, scans=10)
    out = tmp_path / "run"
    ckpts, diags = ros.trainer_outputs(NODE)

    # Run 1: crash (SIGKILL) right after the first published checkpoint.
    # STEPS: long enough that the pause below lands mid-run on a fast machine too (40 were done
    # before the pause arrived, once, on a fast 2-core host).
    node = NodeProcess("direg_ros.trainer_node", _params(bags, out, STEPS), tmp_path / "run1.log")
    try:
        wait_until(lambda: len(ckpts) >= 1, 90, "the first checkpoint on ~/checkpoint")
        assert Path(ckpts[0]).name == "step_00000002.pt" and Path(ckpts[0]).is_file()
        assert load_checkpoint(ckpts[0]).step == 2
        node.proc.send_signal(signal.SIGKILL)
        node.proc.wait(10)
    finally:
        node.stop()
    step_at_crash = load_checkpoint(out / "last.pt").step
    assert step_at_crash >= 2

    # Run 2: resumes from the newest checkpoint, loses at most one chunk; pause / save / resume.
    ckpts.clear()
    node = NodeProcess("direg_ros.trainer_node", _params(bags, out, STEPS), tmp_path / "run2.log")
    try:
        wait_until(lambda: "resumed from" in node.text(), 60, "the resume log line")
        assert f"at step {step_at_crash}" in node.text()
        reply = ros.call(Trigger, f"{NODE}/pause")
        assert reply.success, reply.message
        wait_until(
            lambda: any(d and d.get("state") == "paused" for d in diags[-5:]),
            60,
            "diagnostics saying paused",
        )
        paused_step = int([d for d in diags if d][-1]["step"])
        saved = ros.call(Trigger, f"{NODE}/save_now")
        assert saved.success and Path(saved.message).is_file(), saved.message
        assert load_checkpoint(saved.message).step == paused_step
        time.sleep(1.0)
        assert int([d for d in diags if d][-1]["step"]) == paused_step, "paused means no steps"
        assert ros.call(Trigger, f"{NODE}/resume").success
        wait_until(
            lambda: any(d and d.get("state") == "done" for d in diags[-5:]), 120, "training done"
        )
        assert int([d for d in diags if d][-1]["step"]) == STEPS
        # No val split in this tiny run, so no best.pt: the last step checkpoint is the newest.
        assert Path(ckpts[-1]).name == f"step_{STEPS:08d}.pt"
        numbered = sorted(p.name for p in out.glob("step_*.pt"))
        assert numbered[-1] == f"step_{STEPS:08d}.pt" and len(numbered) <= 3
        done = ros.call(Trigger, f"{NODE}/pause")
        assert not done.success and done.message == "training is done", done.message
        # A late joiner still gets the newest checkpoint (transient local).
        late: list[str] = []
        ros.node.create_subscription(
            String, f"{NODE}/checkpoint", lambda m: late.append(m.data), latched_qos()
        )
        wait_until(lambda: len(late) == 1, 20, "the latched checkpoint for a late joiner")
        assert late == [ckpts[-1]]
        assert node.alive()
    finally:
        node.stop()


def _spawned_children(pid: int) -> list[str]:
    """Command lines of ``pid``'s children started by multiprocessing's spawn (a labeller; not its
    resource tracker, which lives as long as the node)."""
    out: list[str] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            kids = (task / "children").read_text().split()
        except OSError:  # a thread that ended meanwhile
            continue
        for k in kids:
            try:
                cmd = Path(f"/proc/{k}/cmdline").read_bytes().decode(errors="replace")
            except OSError:  # exited meanwhile
                continue
            if "spawn_main" in cmd:
                out.append(cmd.replace("\0", " "))
    return out


def test_the_labeller_process_inside_the_node(ros: RosHarness, tmp_path: Path) -> None:
    """The radar default (teacher overlapped in a spawned process) inside a node started with
    ``python -m``: every chunk's fit starts and stops its labeller, none is left behind."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    from direg_core.training.checkpoint import load_checkpoint

    bags = write_synthetic_drive_bags(tmp_path / "bags", drives=2, scans=10)
    latched = QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
    )
    ckpts = ros.collect(String, f"{NODE}/checkpoint", latched, transform=lambda m: m.data)
    params = _params(bags, tmp_path / "run", 6)
    params["overrides"] = OVERRIDES + ["train.overlap_teacher=true", "train.overlap_worker=process"]
    node = NodeProcess("direg_ros.trainer_node", params, tmp_path / "node.log")
    try:
        wait_until(lambda: bool(_spawned_children(node.proc.pid)), 90, "a labeller process")
        wait_until(
            lambda: any(Path(c).name == "step_00000006.pt" for c in ckpts),
            120,
            "the step-6 checkpoint (three chunks, three labeller processes)",
        )
        ck = load_checkpoint(tmp_path / "run" / "step_00000006.pt")
        assert ck.step == 6 and "label_teacher" in ck.trainer_state  # the overlap was on
        wait_until(lambda: not _spawned_children(node.proc.pid), 20, "no labeller process left")
        assert node.alive(), node.text()
    finally:
        node.stop()
    assert "Traceback" not in node.text(), node.text()


def test_offline_training_from_a_scan_store(ros: RosHarness, tmp_path: Path) -> None:
    """'bags' naming one store (direg index): the node trains from it, reading scans lazily."""
    from direg_core.config import DataConfig
    from direg_core.store.index import index_recordings
    from direg_core.training.checkpoint import load_checkpoint

    bags = write_synthetic_drive_bags(tmp_path / "bags", drives=2, scans=10)
    mining = dict(within_drive_gaps=[1], tile_size=10000.0, split_fractions=[1.0, 0.0, 0.0])
    data = DataConfig()
    data.mining = type(data.mining)(**{**data.mining.__dict__, **mining})
    index_recordings(bags, tmp_path / "store", data, progress=False)
    node = NodeProcess(
        "direg_ros.trainer_node", _params([tmp_path / "store"], tmp_path / "run", 2), tmp_path / "n"
    )
    try:
        wait_until(lambda: (tmp_path / "run" / "step_00000002.pt").is_file(), 120, "step 2")
        assert load_checkpoint(tmp_path / "run" / "step_00000002.pt").step == 2
        assert node.alive(), node.text()
    finally:
        node.stop()
    assert "scan store" in node.text() and "Traceback" not in node.text(), node.text()


def test_offline_training_under_torchrun_from_the_node(ros: RosHarness, tmp_path: Path) -> None:
    """nproc 2: the node runs ``direg train --nproc 2`` as a child group, publishes each
    checkpoint the ranks write (trained by 2 ranks), saves now and pauses by stopping the group
    (which saves), and resumes it from that checkpoint to the end."""
    from std_srvs.srv import Trigger

    from direg_core.training.checkpoint import load_checkpoint

    bags = write_synthetic_drive_bags(tmp_path / "bags", drives=2, scans=10)
    out = tmp_path / "run"
    ckpts, diags = ros.trainer_outputs(NODE)
    params = {**_params(bags, out, 40), "nproc": 2, "diagnostics_period_s": 0.05}
    node = NodeProcess("direg_ros.trainer_node", params, tmp_path / "node.log")
    try:
        wait_until(lambda: len(ckpts) >= 1, 180, "the first checkpoint of the torchrun ranks")
        first = load_checkpoint(ckpts[0])
        assert first.trainer_state["world_size"] == 2 and first.step >= 2
        # save_now waits for the group to stop and save (half a second or more); the node goes on
        # publishing diagnostics meanwhile (its services have their own thread; a blocked
        # executor thread would publish one at most, after the reply).
        ros.client(Trigger, f"{NODE}/save_now")  # matched first: the timing below is the save's
        before, t0 = len(diags), time.monotonic()
        saved = ros.call(Trigger, f"{NODE}/save_now")
        waited, during = time.monotonic() - t0, len(diags) - before
        assert saved.success and Path(saved.message).is_file(), saved.message
        assert during >= 2, f"{during} diagnostics in the {waited:.2f} s save_now waited"
        assert ros.call(Trigger, f"{NODE}/pause").success
        wait_until(
            lambda: any(d and d.get("state") == "paused" for d in diags[-5:]),
            120,
            "diagnostics saying paused (the group stopped)",
        )
        paused_step = load_checkpoint(out / "last.pt").step
        assert first.step <= paused_step < 40  # stopped mid-run, and saved where it stopped
        assert ckpts[-1].endswith(f"step_{paused_step:08d}.pt")  # ... and published it
        assert ros.call(Trigger, f"{NODE}/resume").success
        wait_until(
            lambda: any(d and d.get("state") == "done" for d in diags[-5:]), 240, "training done"
        )
        done = [d for d in diags if d][-1]
        assert int(done["step"]) == 40 and int(done["processes"]) == 2
        final = load_checkpoint(out / "last.pt")
        assert final.step == 40 and final.trainer_state["world_size"] == 2
        assert Path(ckpts[-1]).name == "step_00000040.pt"
        assert "--resume" in node.text()  # the second start continued from the saved step
        assert (out / "train.log").is_file()
        assert node.alive(), node.text()
    finally:
        node.stop()
    assert "Traceback" not in node.text(), node.text()
