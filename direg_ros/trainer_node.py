"""trainer_node: DiReg training as a ROS node, offline on bags or live on arriving scans.

A thin shell over ``direg_core.training.trainer.Trainer``, which runs on a worker thread in chunks
of ``checkpoint_every_steps`` (``Trainer.fit(until_step=...)``); after each chunk the checkpoint is
linked to a step-numbered file and its path published on ``~/checkpoint`` (std_msgs/String,
transient local: ``register_node`` hot-reloads it, a late joiner still gets the newest).
A restart resumes from ``out_dir/last.pt`` (the newest), so at most one chunk is lost.

- offline: ``bags`` -> ``direg_core.io.bags.read_scans`` -> ``direg_core.io.pairs.mine_pairs`` ->
  train on the train split, select on the val split. With ``nproc`` > 1 the training is
  ``direg train --nproc N`` (torchrun ranks, DDP) in a child process group
  (``direg_core.training.child``); the node publishes each ``last.pt`` it writes, and pause /
  save_now stop the group (which saves) and resume starts it again from that checkpoint.
- live: subscribes to ``points`` (PointCloud2) and ``initial_guess`` (nav_msgs/Odometry, the coarse
  poses training needs), keeps the newest ``buffer_size`` scans, re-mines pairs from the buffer
  before every chunk (cross-drive as offline, plus within-drive ``live_gaps``) and trains on them;
  callbacks only append to the buffer, so the executor never waits on training.

Services (std_srvs/Trigger): ``~/save_now``, ``~/pause``, ``~/resume``, served on their own thread
by the companion node ``<name>_services`` (``direg_ros.service_thread``): ``save_now`` waits for
the step to end, and the node's single executor thread must not. Progress: the log and
``/diagnostics``.
"""

from __future__ import annotations

import concurrent.futures
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger

from direg_core.cloud import Scan, ScanPair
from direg_core.errors import DiregError, DiregInputError
from direg_ros import messages
from direg_ros.entry import node_main, spin_node
from direg_ros.model_loading import resolve_device
from direg_ros.params import TrainerNodeParams, declare_parameters
from direg_ros.qos import input_qos, latched_qos, output_qos
from direg_ros.service_thread import ServiceThread
from direg_ros.sync import PoseBuffer
from direg_ros.trainer_setup import config_from_params, link_checkpoint, mine_live_pairs

SUMMARY = """trainer_node: trains a DiReg model without ground truth, offline on bags or live on
arriving scans, and publishes its checkpoints on ~/checkpoint.

topics and services:
  in   points          sensor_msgs/PointCloud2       mode live
  in   initial_guess   nav_msgs/Odometry             mode live (the coarse poses)
  out  ~/checkpoint    std_msgs/String               transient local, every checkpoint_every_steps
  out  /diagnostics    diagnostic_msgs/DiagnosticArray
  srv  ~/save_now, ~/pause, ~/resume                 std_srvs/Trigger"""
NEW_DRIVE_GAP_NS = 5_000_000_000  # live: a stamp gap this long (or backwards) starts a new drive


class TrainerNode(Node):
    """rclpy shell around ``Trainer``: inputs, a worker thread, checkpoints, services and
    diagnostics."""

    def __init__(self, node_name: str = "trainer_node", **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.p = declare_parameters(self, TrainerNodeParams)
        self.device = resolve_device(self.p.device, self.get_logger().warning)
        self.cfg = config_from_params(self.p, self.device)
        self.out_dir = Path(self.p.out_dir)
        self.state, self.error = "starting", ""
        self.trainer: Any = None
        self.train_pairs = self.val_pairs = 0
        self.last_checkpoint = ""
        self.scans_received = self.scans_rejected = 0
        self._buffer: deque[Scan] = deque(maxlen=self.p.buffer_size)
        self._buffer_lock = threading.Lock()
        self._poses = PoseBuffer(int(0.5e9))
        self._drive, self._last_stamp, self._index = 0, None, 0
        self._paused = threading.Event()
        self._shutdown = threading.Event()
        self._fit_running = False
        self._save_waiters: list[concurrent.futures.Future] = []
        self._lock = threading.Lock()
        self._t_chunk: tuple[float, int] | None = None
        self._steps_per_s = 0.0
        # nproc > 1: the child process group, the progress its checkpoints show, a stop request
        self._child: Any = None
        self._child_step = self._child_total = 0
        self._child_stop = threading.Event()
        if self.p.nproc > 1 and self.p.mode != "offline":
            raise DiregInputError(f"nproc={self.p.nproc} needs mode offline (live trains in-node)")

        self.pub_ckpt = self.create_publisher(String, "~/checkpoint", latched_qos())
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", output_qos())
        # save_now blocks until the step ends and the checkpoint is written: on their own thread,
        # the services never stall the scans, the timer or the node's one executor thread.
        self._service_thread = ServiceThread(self)
        self._service_thread.create_service(Trigger, "save_now", self._on_save_now)
        self._service_thread.create_service(Trigger, "pause", self._on_pause)
        self._service_thread.create_service(Trigger, "resume", self._on_resume)
        self.create_timer(self.p.diagnostics_period_s, self._publish_diagnostics)
        if self.p.mode == "live":
            qin = input_qos(self.p.qos_reliability, self.p.qos_depth)
            self.create_subscription(PointCloud2, "points", self._on_points, qin)
            self.create_subscription(Odometry, "initial_guess", self._on_initial_guess, qin)
        self._worker = threading.Thread(target=self._work, name="direg_trainer", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"trainer_node up: mode={self.p.mode} device={self.device} "
            f"out_dir={self.out_dir} checkpoint every "
            f"{self.p.checkpoint_every_steps} steps"
        )

    # -- live inputs (callbacks only append) ---------------------------------------------------
    def _on_initial_guess(self, msg: Odometry) -> None:
        try:
            stamp, T = messages.odometry_pose(msg)
        except ValueError:
            return
        with self._buffer_lock:
            self._poses.add(stamp, T)

    def _on_points(self, msg: PointCloud2) -> None:
        from direg_core.io.pointcloud2 import pointcloud2_to_scan

        self.scans_received += 1
        try:
            scan = pointcloud2_to_scan(msg, self.cfg.voxel.feature_fields)
        except DiregError as e:
            self.scans_rejected += 1
            self.get_logger().warning(f"rejected cloud: {e}", throttle_duration_sec=5.0)
            return
        with self._buffer_lock:
            if self._last_stamp is not None and not (
                0 < scan.stamp_ns - self._last_stamp < NEW_DRIVE_GAP_NS
            ):
                self._drive += 1  # a replay restarted or the car paused: a new "drive"
                self._index = 0
            self._last_stamp = scan.stamp_ns
            T = self._poses.pose_at(scan.stamp_ns)
            if T is None:
                self.scans_rejected += 1
                return  # no coarse pose: training cannot pair it
            scan.T_map_from_sensor_coarse = T
            scan.drive, scan.index = f"live-{self._drive}", self._index
            self._index += 1
            self._buffer.append(scan)

    # -- worker --------------------------------------------------------------------------------
    def _work(self) -> None:
        try:
            if self.p.mode == "offline" and self.p.nproc > 1:
                self._torchrun_loop()
            elif self.p.mode == "offline":
                self.state = "reading bags"
                train, val = self._offline_pairs()
                self._train_loop(lambda: (train, val), rebuild=False)
            else:
                self._train_loop(self._live_pairs, rebuild=True)
        except Exception as e:  # reported, the node stays up with its last checkpoint latched
            self.state, self.error = "failed", f"{type(e).__name__}: {e}"
            self.get_logger().error(f"training failed: {self.error}")
        finally:
            if self.trainer is not None:
                self.trainer.close()  # a labeller process kept between chunks ends with the work
            self._release_waiters()

    def _offline_pairs(self) -> tuple[Sequence[ScanPair], Sequence[ScanPair]]:
        from direg_core.io.bags import read_scans
        from direg_core.io.pairs import mine_pairs
        from direg_core.store.scan_store import is_store

        if not self.p.bags:
            raise DiregInputError(
                "mode offline needs the 'bags' parameter (bag files or folders, or one scan store)"
            )
        if len(self.p.bags) == 1 and is_store(self.p.bags[0]):  # read lazily, as direg train does
            from direg_core.store.pairs import store_splits

            self.state = "mining pairs"
            store = store_splits(self.p.bags[0], self.cfg.data.mining)
            self.get_logger().info(
                f"scan store {self.p.bags[0]}: {len(store['train'])} train / "
                f"{len(store['val'])} val pairs"
            )
            return store["train"], store["val"]
        scans = read_scans(self.p.bags, self.cfg.data, feature_names=self.cfg.voxel.feature_fields)
        self.state = "mining pairs"
        splits = mine_pairs(scans, self.cfg.data.mining)
        self.get_logger().info(
            f"{len(scans)} scans from {len(self.p.bags)} bag path(s): "
            f"{len(splits['train'])} train / {len(splits['val'])} val pairs"
        )
        return splits["train"], splits["val"]

    def _live_pairs(self) -> tuple[list[ScanPair], list[ScanPair]] | None:
        with self._buffer_lock:
            scans = list(self._buffer)
        train, val = mine_live_pairs(scans, self.cfg, self.p.live_gaps)
        return (train, val) if len(train) >= self.p.min_pairs else None

    def _make_trainer(self, train: Sequence[ScanPair], val: Sequence[ScanPair]) -> Any:
        from direg_core.training.trainer import Trainer

        last = self.out_dir / "last.pt"
        resume = last if (last.is_file() and (self.p.resume or self.trainer is not None)) else None
        trainer = Trainer(self.cfg, train, val, self.out_dir, resume_from=resume)
        if resume is not None and self.trainer is None:
            self.get_logger().info(f"resumed from {resume} at step {trainer.step}")
        return trainer

    def _train_loop(self, get_pairs: Callable[[], Any], rebuild: bool) -> None:
        every = self.p.checkpoint_every_steps
        while not self._shutdown.is_set():
            if self._paused.is_set():
                self.state = "paused"
                self._paused_wait()
                continue
            pairs = get_pairs()
            if pairs is None:
                self.state = "waiting for pairs"
                self._shutdown.wait(1.0)
                continue
            train, val = pairs
            if self.trainer is None or rebuild:
                if self.trainer is not None:
                    self.trainer.close()  # its labeller holds the previous chunk's pairs
                self.trainer = self._make_trainer(train, val)
                self.train_pairs, self.val_pairs = len(train), len(val)
            tr = self.trainer
            if tr.step >= tr.total_steps:
                break
            self.state = "training"
            target = min(tr.total_steps, (tr.step // every + 1) * every)
            self._t_chunk = (time.perf_counter(), tr.step)
            interrupted = False
            with self._lock:
                self._fit_running = True
                tr.clear_stop()
            try:
                # Offline the pairs stay: the labeller process lives on to the next chunk.
                tr.fit(progress=False, until_step=target, keep_labeller=not rebuild)
            except KeyboardInterrupt:  # our own stop request: save / pause / shutdown
                interrupted = True
            finally:
                with self._lock:
                    self._fit_running = False
            t0, s0 = self._t_chunk
            if tr.step > s0:
                self._steps_per_s = (tr.step - s0) / max(1e-9, time.perf_counter() - t0)
            self._publish_checkpoint(tr.step)
            fmr = tr.last_val.fmr if tr.last_val is not None else float("nan")
            self.get_logger().info(
                f"step {tr.step}/{tr.total_steps} ({self._steps_per_s:.2f} "
                f"steps/s) val FMR {fmr:.3f}" + (" (interrupted on request)" if interrupted else "")
            )
        if self.trainer is not None and not self._shutdown.is_set():
            self._done(self.trainer.step)

    def _done(self, step: int) -> None:
        best = self.out_dir / "best.pt"
        if best.is_file():
            self.last_checkpoint = str(best)
            self.pub_ckpt.publish(String(data=str(best)))
        self.state = "done"
        self.get_logger().info(f"training done at step {step}; published {self.last_checkpoint}")

    def _torchrun_loop(self) -> None:
        """nproc > 1: run ``direg train --nproc N`` as a child group until it finishes; stop it
        (it saves ``last.pt``) to pause or to save now, start it again to resume."""
        from direg_core.training.child import TrainingProcess

        child = TrainingProcess(
            self.cfg, self.p.bags, self.out_dir, self.p.nproc, self.p.max_restarts
        )
        with self._lock:
            self._child = child
        resume = self.p.resume and (self.out_dir / "last.pt").is_file()
        stopped_by_us = True  # nothing started yet
        while not self._shutdown.is_set():
            self._child_checkpoint(child)
            if child.running:
                if self._child_stop.is_set() or self._paused.is_set():
                    self.state = "saving"
                    child.stop()
                    self._child_stop.clear()
                    self._child_checkpoint(child)  # what the stop saved
                    self._release_waiters()
                    resume, stopped_by_us = True, True
                else:
                    self._shutdown.wait(0.5)
                continue
            if not stopped_by_us:  # the group ended on its own
                if child.returncode == 0:
                    self._child_checkpoint(child)
                    self._done(self._child_step)
                    return
                raise DiregError(
                    f"direg train --nproc {self.p.nproc} exited with status {child.returncode}; "
                    f"the end of {child.log_path}:\n{child.log_tail()}"
                )
            if self._paused.is_set():
                self.state = "paused"
                self._paused_wait()
                continue
            self.state = "training"
            child.start(resume)
            self.get_logger().info(
                f"started {' '.join(child.command(resume))} (log: {child.log_path})"
            )
            resume, stopped_by_us = True, False
            self._t_chunk = (time.perf_counter(), self._child_step)
        child.stop()

    def _child_checkpoint(self, child: Any) -> None:
        """Publish a ``last.pt`` the child wrote since the last look."""
        seen = child.new_checkpoint()
        if seen is None:
            return
        if self._t_chunk is not None and seen.step > self._t_chunk[1]:
            t0, s0 = self._t_chunk
            self._steps_per_s = (seen.step - s0) / max(1e-9, time.perf_counter() - t0)
        self._t_chunk = (time.perf_counter(), seen.step)
        self._child_step, self._child_total = seen.step, seen.total_steps
        self._publish_checkpoint(seen.step)
        self.get_logger().info(
            f"step {seen.step}/{seen.total_steps} ({self._steps_per_s:.2f} steps/s, "
            f"{self.p.nproc} ranks)"
        )

    def _publish_checkpoint(self, step: int) -> None:
        last = self.out_dir / "last.pt"
        if not last.is_file():
            return
        path = link_checkpoint(last, step, self.p.keep_checkpoints)
        self.last_checkpoint = str(path)
        self.pub_ckpt.publish(String(data=str(path)))
        self._release_waiters()

    def _release_waiters(self) -> None:
        with self._lock:
            waiters, self._save_waiters = self._save_waiters, []
        for w in waiters:
            if not w.done():
                ok = bool(self.last_checkpoint)
                w.set_result((ok, self.last_checkpoint if ok else f"no checkpoint ({self.state})"))

    def _paused_wait(self) -> None:
        while self._paused.is_set() and not self._shutdown.is_set():
            self._release_waiters()  # a save while paused: the pause already saved
            self._shutdown.wait(0.2)

    def _interrupt(self) -> bool:
        """Ask a running ``fit`` to stop after its current step (it then saves last.pt)."""
        with self._lock:
            if self._fit_running and self.trainer is not None:
                self.trainer.request_stop()
                return True
            if self._child is not None and self._child.running:
                self._child_stop.set()  # the loop stops the group, which saves, and restarts it
                return True
        return False

    # -- services ------------------------------------------------------------------------------
    def _on_save_now(
        self, request: Trigger.Request, response: Trigger.Response
    ) -> Trigger.Response:
        fut: concurrent.futures.Future = concurrent.futures.Future()
        with self._lock:
            self._save_waiters.append(fut)
        if not self._interrupt():
            # Not mid-chunk: the newest checkpoint already holds the state.
            self._release_waiters()
        ok, msg = fut.result(timeout=600)
        response.success, response.message = ok, msg
        return response

    def _on_pause(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self.state in ("done", "failed"):  # the loop has ended: nothing would ever pause
            response.success, response.message = False, f"training is {self.state}"
            return response
        self._paused.set()
        self._interrupt()
        response.success, response.message = True, "pausing after the current step"
        return response

    def _on_resume(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        was = self._paused.is_set()
        self._paused.clear()
        response.success, response.message = True, "resumed" if was else "was not paused"
        return response

    # -- diagnostics ---------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        tr = self.trainer
        level = {"failed": "ERROR", "paused": "WARN"}.get(self.state, "OK")
        values: dict[str, Any] = {
            "mode": self.p.mode,
            "state": self.state,
            "step": tr.step if tr else self._child_step,
            "total_steps": tr.total_steps if tr else self._child_total,
            "steps_per_s": self._steps_per_s,
            "train_pairs": self.train_pairs,
            "val_pairs": self.val_pairs,
            "last_checkpoint": self.last_checkpoint,
            "device": self.device,
            "processes": self.p.nproc,
            "val_fmr": tr.last_val.fmr if tr is not None and tr.last_val is not None else "",
            "best_fmr": tr.best_key[0] if tr is not None and tr.best_key else "",
        }
        if self.p.mode == "live":
            values.update(
                buffer_scans=len(self._buffer),
                scans_received=self.scans_received,
                scans_rejected=self.scans_rejected,
            )
        msg = self.error or (f"{self.state}: step {values['step']}/{values['total_steps']}")
        self.pub_diag.publish(
            messages.diagnostic_array(
                f"{self.get_name()}: training",
                self.p.mode,
                level,
                msg,
                values,
                self.get_clock().now().nanoseconds,
            )
        )

    def destroy_node(self) -> None:
        self._shutdown.set()
        self._interrupt()
        self._worker.join(timeout=60)
        self._release_waiters()  # a save_now still waiting gets its answer before the thread ends
        self._service_thread.close()
        super().destroy_node()


def run(args: Sequence[str] | None = None, node_name: str = "trainer_node") -> int:
    """Start rclpy and spin a ``TrainerNode`` until shutdown, on one executor thread (the
    services have their own: ``direg_ros.service_thread``)."""
    return spin_node(TrainerNode, node_name, args)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (``ros2 run direg_ros trainer_node``); ``--help`` prints the parameters."""
    return node_main(argv, TrainerNodeParams, "trainer_node", SUMMARY, run)


if __name__ == "__main__":
    sys.exit(main())
