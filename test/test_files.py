"""Cloud files (.npy/.pcd/.ply), pairs CSV and matrix text files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from direg_core.cloud import Scan
from direg_core.errors import DiregInputError
from direg_core.io.cloud_formats import lzf_decompress
from direg_core.io.files import (
    PairEntry,
    load_cloud,
    load_matrix_txt,
    load_pairs_csv,
    read_pairs_csv,
    save_cloud,
    save_matrix_txt,
    write_pairs_csv,
)
from direg_core.transforms import se2


def _scan(n: int = 50) -> Scan:
    rng = np.random.default_rng(0)
    return Scan(
        points=rng.normal(0, 20, (n, 3)),
        features=rng.uniform(0, 50, (n, 2)).astype(np.float32),
        feature_names=("intensity", "v_r"),
    )


@pytest.mark.parametrize("name", ["c.pcd", "c.ply", "c.npy"])
@pytest.mark.parametrize("binary", [True, False])
def test_save_load_round_trip(tmp_path: Path, name: str, binary: bool) -> None:
    scan = _scan()
    path = save_cloud(tmp_path / name, scan, binary=binary)
    back = load_cloud(path, ("rcs", "v_r"))  # 'rcs' finds the intensity field by alias
    assert back.feature_names == ("rcs", "v_r") and back.frame_id == "c"
    dtype = np.float64 if name.endswith(".npy") else np.float32
    np.testing.assert_allclose(back.points, scan.points.astype(dtype), rtol=1e-7)
    np.testing.assert_allclose(back.features, scan.features, rtol=1e-6)


def test_npy_columns_and_errors(tmp_path: Path) -> None:
    arr = np.random.default_rng(1).normal(size=(10, 5))
    np.save(tmp_path / "cloud.npy", arr)
    with pytest.raises(
        DiregInputError,
        match=r"cloud.npy has 5 columns; the checkpoint expects "
        r"3 \(x, y, rcs\) or 4 \(x, y, z, rcs\)",
    ):
        load_cloud(tmp_path / "cloud.npy", ("rcs",), dim=2, expected_by="the checkpoint")
    s = load_cloud(tmp_path / "cloud.npy", ("rcs", "v_r"), dim=3)
    np.testing.assert_allclose(s.feature("v_r"), arr[:, 4].astype(np.float32))
    planar = load_cloud(tmp_path / "cloud.npy", ("a", "b", "c"), dim=2)  # x, y then 3 features
    np.testing.assert_array_equal(planar.points[:, 2], 0)
    arr[3, 1] = np.nan
    np.save(tmp_path / "nan.npy", arr[:, :3])
    assert len(load_cloud(tmp_path / "nan.npy")) == 9
    with pytest.raises(DiregInputError, match="not found"):
        load_cloud(tmp_path / "nope.npy")
    (tmp_path / "c.xyz").write_text("1 2 3\n")
    with pytest.raises(DiregInputError, match="unsupported cloud format '.xyz'"):
        load_cloud(tmp_path / "c.xyz")


def test_missing_feature_is_named(tmp_path: Path) -> None:
    save_cloud(tmp_path / "c.pcd", Scan(points=np.zeros((3, 3))))
    with pytest.raises(
        DiregInputError,
        match=r"c.pcd has no field for feature 'rcs' \(looked for "
        r"rcs, amplitude, snr, intensity; fields: x, y, z\)",
    ):
        load_cloud(tmp_path / "c.pcd", ("rcs",))


def test_ply_written_by_open3d(tmp_path: Path) -> None:
    o3d = pytest.importorskip("open3d")
    pts = np.random.default_rng(2).normal(size=(40, 3))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.colors = o3d.utility.Vector3dVector(np.full((40, 3), 0.5))
    for ascii_ in (True, False):
        o3d.io.write_point_cloud(str(tmp_path / "o.ply"), pc, write_ascii=ascii_)
        np.testing.assert_allclose(
            load_cloud(tmp_path / "o.ply").points, pts, atol=1e-5
        )  # ascii: 6 digits


def test_pcd_binary_compressed(tmp_path: Path) -> None:
    assert lzf_decompress(bytes([2]) + b"abc" + bytes([0x80, 2]), 9) == b"abcabcabc"
    xyz = np.arange(12, dtype="<f4").reshape(4, 3)
    column_major = b"".join(xyz[:, k].tobytes() for k in range(3))
    # a valid LZF stream of literal runs only (<= 32 bytes each)
    lzf = b"".join(
        bytes([len(c) - 1]) + c
        for c in (column_major[i : i + 32] for i in range(0, len(column_major), 32))
    )
    head = (
        b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 4\nHEIGHT 1\n"
        b"POINTS 4\nDATA binary_compressed\n"
    )
    (tmp_path / "z.pcd").write_bytes(
        head + np.array([len(lzf), len(column_major)], "<u4").tobytes() + lzf
    )
    np.testing.assert_array_equal(load_cloud(tmp_path / "z.pcd").points, xyz)
    with pytest.raises(DiregInputError, match="LZF"):
        lzf_decompress(bytes([0x80, 9]), 9)


def test_real_pcd_files(shared_data: Path) -> None:
    des = load_cloud(shared_data / "3dmatch_demo_pairs/mac_redkitchen_0_7_fullres/des.pcd")
    assert des.points.shape == (258342, 3)
    lidar = load_cloud(shared_data / "lidar_hdl32_pair_fast_gicp/251370668.pcd", ("intensity",))
    assert len(lidar) == 69088 and 0 <= lidar.features.min() and lidar.features.max() <= 255
    T = load_matrix_txt(shared_data / "lidar_hdl32_pair_fast_gicp/relative.txt")
    assert T[0, 3] == pytest.approx(0.485657)


def test_pairs_csv_round_trip(tmp_path: Path) -> None:
    (tmp_path / "clouds").mkdir()
    entries = [
        PairEntry(
            tmp_path / "clouds/a.npy", tmp_path / "clouds/b.npy", se2(1, 2, 0.3), se2(1.1, 2, 0.3)
        ),
        PairEntry(tmp_path / "clouds/c.npy", tmp_path / "clouds/d.npy", None, None),
    ]
    csv = write_pairs_csv(tmp_path / "pairs.csv", entries)
    text = csv.read_text().splitlines()
    assert text[0] == "source,target,T_target_from_source,prior"
    assert text[1].startswith("clouds/a.npy,clouds/b.npy,")
    back = read_pairs_csv(csv)
    assert back[0].source == tmp_path / "clouds/a.npy"
    np.testing.assert_array_equal(back[0].T_target_from_source, se2(1, 2, 0.3))
    np.testing.assert_array_equal(back[0].prior, se2(1.1, 2, 0.3))
    assert back[1].T_target_from_source is None and back[1].prior is None
    for name in "abc":
        save_cloud(tmp_path / f"clouds/{name}.npy", Scan(points=np.ones((3, 3))))
    save_cloud(tmp_path / "clouds/d.npy", Scan(points=np.ones((3, 3))))
    write_pairs_csv(
        tmp_path / "p2.csv",
        entries + [PairEntry(tmp_path / "clouds/a.npy", tmp_path / "clouds/c.npy", None, None)],
    )
    pairs = load_pairs_csv(tmp_path / "p2.csv")
    assert [p.name for p in pairs] == ["a.npy->b.npy", "c.npy->d.npy", "a.npy->c.npy"]
    assert pairs[0].source is pairs[2].source  # read once, shared
    np.testing.assert_array_equal(pairs[0].T_prior, se2(1.1, 2, 0.3))
    np.testing.assert_array_equal(pairs[1].T_prior, np.eye(4))
    # an empty prior cell is a placeholder, not an identity guess to gate or score poses by
    assert [p.prior_known for p in pairs] == [True, False, False]
    (tmp_path / "bad.csv").write_text("src,tgt,T\n")
    with pytest.raises(DiregInputError, match="header is src,tgt,T; expected source,target"):
        read_pairs_csv(tmp_path / "bad.csv")
    (tmp_path / "bad2.csv").write_text("source,target,T_target_from_source\na,b,1 0 0\n")
    with pytest.raises(DiregInputError, match=r"bad2.csv:2 T_target_from_source: expected 16"):
        read_pairs_csv(tmp_path / "bad2.csv")


def test_matrix_txt_forms(tmp_path: Path) -> None:
    T = se2(3, -1, 0.2)
    save_matrix_txt(tmp_path / "T.txt", T)
    np.testing.assert_array_equal(load_matrix_txt(tmp_path / "T.txt"), T)
    np.savetxt(
        tmp_path / "se2.txt",
        [[np.cos(0.2), -np.sin(0.2), 3], [np.sin(0.2), np.cos(0.2), -1], [0, 0, 1]],
    )
    np.testing.assert_allclose(load_matrix_txt(tmp_path / "se2.txt"), T, atol=1e-15)
    np.savetxt(tmp_path / "kitti.txt", T[:3].reshape(1, 12))
    np.testing.assert_allclose(load_matrix_txt(tmp_path / "kitti.txt"), T)
    np.savetxt(tmp_path / "scaled.txt", 2 * T)
    with pytest.raises(DiregInputError, match="scaled.txt: not a rigid transform"):
        load_matrix_txt(tmp_path / "scaled.txt")
