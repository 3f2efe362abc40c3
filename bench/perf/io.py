"""Bag read throughput and PointCloud2 conversion cost, on data this script makes itself.

    python -m bench.perf.io [--quick] [--scans N]

Writes one synthetic radar drive (~300 detections per scan, x y z rcs v_r, GNSS + GT odometry,
a mount on /tf_static) to a temporary folder as MCAP and as sqlite3, reads it back with
``BagReader`` (scans/s, poses interpolated), and times PointCloud2 decode (``pointcloud2_to_scan``)
and encode (``scan_to_pointcloud2``) per scan for a 300-point radar scan and a ~70k-point LiDAR scan
(the real HDL-32E scan in ../shared/data when present), for rosbags and rclpy messages. Figures:
printed, and as JSON in ``--json`` (default runs/bench/io.json).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bench.common import SHARED_DATA, add_json_arg, write_json
from direg_core.cloud import Scan
from direg_core.io.bag_writer import write_drive_bag
from direg_core.io.bags import BagReader
from direg_core.io.pointcloud2 import pointcloud2_to_scan
from direg_core.io.pointcloud2_encode import scan_to_pointcloud2
from direg_core.transforms import se2

LIDAR_PCD = SHARED_DATA / "lidar_hdl32_pair_fast_gicp" / "251370668.pcd"


def radar_drive(n: int, points: int = 300, seed: int = 0) -> list[Scan]:
    rng = np.random.default_rng(seed)
    scans = []
    for i in range(n):
        t = i / 13.0
        m = int(rng.integers(points - 50, points + 50))
        scans.append(
            Scan(
                points=np.c_[rng.uniform(0, 150, (m, 2)), np.zeros(m)],
                features=rng.normal(0, 5, (m, 2)).astype(np.float32),
                feature_names=("rcs", "v_r"),
                stamp_ns=10**18 + int(t * 1e9),
                frame_id="radar",
                T_map_from_sensor_gt=se2(10 * t, 0, 0.02 * t),
                T_map_from_sensor_coarse=se2(10 * t + 1.5, 0.5, 0.02 * t + 0.01),
                drive="bench",
                index=i,
            )
        )
    return scans


def lidar_scan() -> tuple[Scan, str]:
    if LIDAR_PCD.is_file():
        from direg_core.io.files import load_cloud

        return load_cloud(LIDAR_PCD, ("intensity",)), f"real HDL-32E ({LIDAR_PCD.name})"
    rng = np.random.default_rng(1)
    return (
        Scan(
            points=rng.normal(0, 20, (70_000, 3)),
            features=rng.uniform(0, 255, (70_000, 1)).astype(np.float32),
            feature_names=("intensity",),
        ),
        "synthetic",
    )


def per_call_us(fn: Callable[[], object], repeats: int) -> float:
    """Median over `repeats` calls (µs); one warm-up call first."""
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e6)


def bench_bags(n: int) -> list[dict]:
    scans = radar_drive(n)
    rows = []
    print(f"bag I/O: {n} radar scans (~300 points), GNSS + GT odometry at scan rate, /tf_static")
    with tempfile.TemporaryDirectory() as tmp:
        for storage in ("mcap", "sqlite3"):
            t = time.perf_counter()
            bag = write_drive_bag(
                Path(tmp) / f"drive_{storage}",
                scans,
                storage=storage,
                T_base_from_radar=se2(3.5, 0.0, 0.0),
            )
            t_write = time.perf_counter() - t
            size = sum(f.stat().st_size for f in bag.iterdir()) / 1e6
            t = time.perf_counter()
            got = sum(1 for _ in BagReader(bag))
            t_read = time.perf_counter() - t
            assert got == n
            print(
                f"  {storage:<8} write {n / t_write:8.0f} scans/s   read {n / t_read:8.0f} scans/s"
                f"   ({size:.1f} MB)"
            )
            rows.append(
                {
                    "storage": storage,
                    "scans": n,
                    "write_scans_per_s": n / t_write,
                    "read_scans_per_s": n / t_read,
                    "size_mb": size,
                }
            )
    return rows


def bench_conversion(repeats: int) -> list[dict]:
    radar = radar_drive(1)[0]
    rows = []
    lidar, what = lidar_scan()
    flavours = ["rosbags"]
    try:
        import sensor_msgs.msg  # noqa: F401

        flavours.append("rclpy")
    except ImportError:
        print("  (rclpy sensor_msgs absent: rosbags messages only)")
    print(f"PointCloud2 conversion per scan (median of {repeats}):")
    for name, scan, reps in (
        ("radar", radar, repeats),
        (f"lidar {what}", lidar, max(5, repeats // 20)),
    ):
        for flavour in flavours:
            msg = scan_to_pointcloud2(scan, msg_cls=flavour)
            dec = per_call_us(lambda m=msg: pointcloud2_to_scan(m), reps)
            enc = per_call_us(lambda f=flavour, s=scan: scan_to_pointcloud2(s, msg_cls=f), reps)
            print(
                f"  {name:<34} {len(scan):>6} pts  {flavour:<7} decode {dec:9.1f} µs   "
                f"encode {enc:9.1f} µs"
            )
            rows.append(
                {
                    "scan": name,
                    "points": len(scan),
                    "messages": flavour,
                    "decode_us": dec,
                    "encode_us": enc,
                    "repeats": reps,
                }
            )
    return rows


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (a few seconds)")
    ap.add_argument("--scans", type=int, default=None, help="scans in the bag (default 2000)")
    add_json_arg(ap, "io")
    args = ap.parse_args(argv)
    n = args.scans or (200 if args.quick else 2000)
    bags = bench_bags(n)
    conversion = bench_conversion(100 if args.quick else 1000)
    write_json(args, {"bags": bags, "pointcloud2": conversion})


if __name__ == "__main__":
    main()
