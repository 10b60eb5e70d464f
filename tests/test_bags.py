"""ros_free_nodes.bags: PointCloud2 decoding/encoding and bag round trips."""

from __future__ import annotations

import os

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from ros_free_nodes.bags import (
    POINTCLOUD2,
    BagCloud,
    BagError,
    array_to_pointcloud2,
    bag_topics,
    pointcloud2_to_array,
    read_bag_clouds,
    write_bag_clouds,
)

ROS2 = get_typestore(Stores.ROS2_HUMBLE)
ROS1 = get_typestore(Stores.ROS1_NOETIC)
FORMATS = {"ros1": "scan.bag", "ros2_mcap": "scan_mcap", "ros2_sqlite3": "scan_sqlite"}
F32, F64, U8, U32 = 7, 8, 2, 6


def _cloud(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    points = rng.normal(scale=3.0, size=(n, 3))
    normals = rng.normal(size=(n, 3))
    return points, normals / np.linalg.norm(normals, axis=1, keepdims=True)


def _msg(fields, data: bytes, *, height, width, point_step, row_step, big=False, store=ROS2):
    """A PointCloud2 message built field by field, as a driver would."""
    field_cls = store.types["sensor_msgs/msg/PointField"]
    header = store.types["std_msgs/msg/Header"](
        stamp=store.types["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id="cam"
    )
    return store.types[POINTCLOUD2](
        header=header,
        height=height,
        width=width,
        fields=[field_cls(name=n, offset=o, datatype=t, count=1) for n, o, t in fields],
        is_bigendian=big,
        point_step=point_step,
        row_step=row_step,
        data=np.frombuffer(data, dtype=np.uint8),
        is_dense=False,
    )


# ---------------------------------------------------------------- messages


def test_message_round_trip_through_cdr():
    points, normals = _cloud(40, 0)
    msg = array_to_pointcloud2(points, normals, frame_id="lidar", stamp_ns=5, typestore=ROS2)
    assert (msg.height, msg.width, msg.point_step, msg.is_dense) == (1, 40, 24, True)
    assert [f.name for f in msg.fields] == ["x", "y", "z", "normal_x", "normal_y", "normal_z"]
    back = ROS2.deserialize_cdr(ROS2.serialize_cdr(msg, POINTCLOUD2), POINTCLOUD2)
    got_p, got_n = pointcloud2_to_array(back)
    np.testing.assert_array_equal(got_p, points.astype(np.float32))
    np.testing.assert_array_equal(got_n, normals.astype(np.float32))
    assert got_p.dtype == np.float64 and back.header.frame_id == "lidar"


def test_ros1_message_has_seq_and_round_trips():
    points, _ = _cloud(7, 1)
    msg = array_to_pointcloud2(points, stamp_ns=3_000_000_004, typestore=ROS1)
    assert msg.header.seq == 0
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (3, 4)
    back = ROS1.deserialize_ros1(ROS1.serialize_ros1(msg, POINTCLOUD2), POINTCLOUD2)
    got_p, got_n = pointcloud2_to_array(back)
    np.testing.assert_array_equal(got_p, points.astype(np.float32))
    assert got_n is None


def test_big_endian_float32_with_extra_fields():
    # x y z (big-endian float32), intensity uint8 at 12, 3 pad bytes, rgb at 16.
    pts = np.array([[1.5, -2.25, 3.0], [0.125, 4.0, -8.5]])
    dt = np.dtype({"names": ["x", "y", "z", "i", "rgb"],
                   "formats": [">f4", ">f4", ">f4", "u1", ">u4"],
                   "offsets": [0, 4, 8, 12, 16], "itemsize": 20})
    rec = np.zeros(2, dtype=dt)
    rec["x"], rec["y"], rec["z"] = pts.T
    rec["i"], rec["rgb"] = 200, 0xFF00FF
    fields = [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, U8), ("rgb", 16, U32)]
    msg = _msg(fields, rec.tobytes(), height=1, width=2, point_step=20, row_step=40, big=True)
    got, normals = pointcloud2_to_array(msg)
    np.testing.assert_array_equal(got, pts)
    assert normals is None
    # The same bytes read as little-endian would be garbage: the flag matters.
    msg.is_bigendian = False
    assert not np.allclose(pointcloud2_to_array(msg)[0], pts)


def test_float64_fields_keep_double_precision():
    pts = np.array([[0.1, 0.2, 0.3], [1e-9, 123456.789012345, -7.0]])
    nrm = np.array([[0.0, 0.0, 1.0], [0.6, 0.8, 0.0]])
    fields = [("x", 0, F64), ("y", 8, F64), ("z", 16, F64),
              ("normal_x", 24, F64), ("normal_y", 32, F64), ("normal_z", 40, F64)]
    data = np.hstack([pts, nrm]).astype("<f8").tobytes()
    msg = _msg(fields, data, height=1, width=2, point_step=48, row_step=96)
    got_p, got_n = pointcloud2_to_array(msg)
    np.testing.assert_array_equal(got_p, pts)  # exact: no float32 round trip
    np.testing.assert_array_equal(got_n, nrm)


def test_nan_points_dropped_in_organised_cloud_with_padding():
    # 2 rows x 3 columns, point_step 16 (4 pad bytes), row_step 56 (8 pad bytes).
    grid = np.arange(18, dtype=np.float64).reshape(2, 3, 3)
    grid[0, 1] = [np.nan, np.nan, np.nan]  # invalid depth pixel
    grid[1, 2, 2] = np.inf
    data = bytearray()
    for row in grid:
        for p in row:
            data += p.astype("<f4").tobytes() + b"\xab" * 4
        data += b"\xcd" * 8
    fields = [("x", 0, F32), ("y", 4, F32), ("z", 8, F32)]
    msg = _msg(fields, bytes(data), height=2, width=3, point_step=16, row_step=56)
    got, _ = pointcloud2_to_array(msg)
    expect = grid.reshape(6, 3)[[0, 2, 3, 4]]
    np.testing.assert_array_equal(got, expect)


def test_decoding_errors():
    xyz = [("x", 0, F32), ("y", 4, F32), ("z", 8, F32)]
    ok = dict(height=1, width=2, point_step=12, row_step=24)
    with pytest.raises(BagError, match=r"no field\(s\) z"):
        pointcloud2_to_array(_msg(xyz[:2], bytes(24), **ok))
    with pytest.raises(BagError, match=r"'y' has datatype 5 \(INT32\)"):
        pointcloud2_to_array(_msg([xyz[0], ("y", 4, 5), xyz[2]], bytes(24), **ok))
    with pytest.raises(BagError, match="data has 20 bytes but height \\* row_step"):
        pointcloud2_to_array(_msg(xyz, bytes(20), **ok))
    with pytest.raises(BagError, match="does not fit in point_step 8"):
        pointcloud2_to_array(_msg(xyz, bytes(16), height=1, width=2, point_step=8, row_step=16))


def test_array_to_pointcloud2_rejects_bad_shapes():
    with pytest.raises(BagError, match=r"points must be an \(n, 3\) array"):
        array_to_pointcloud2(np.zeros((4, 2)), typestore=ROS2)
    with pytest.raises(BagError, match="normals has 3 rows but points has 4"):
        array_to_pointcloud2(np.zeros((4, 3)), np.zeros((3, 3)), typestore=ROS2)


# ---------------------------------------------------------------- bags


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_bag_round_trip(tmp_path, fmt):
    p0, n0 = _cloud(100, 2)
    p1, _ = _cloud(30, 3)
    p1[4] = np.nan
    path = tmp_path / FORMATS[fmt]
    # Written out of order: reading must come back in timestamp order.
    out = write_bag_clouds(
        path, [(2_500_000_000, p1, None), (1_000_000_001, p0, n0)],
        topic="/scan", frame_id="lidar", format=fmt,
    )
    assert out == path and path.exists()
    assert path.is_file() == (fmt == "ros1")
    assert bag_topics(path) == {"/scan": POINTCLOUD2}
    clouds = list(read_bag_clouds(path))
    assert [(c.index, c.stamp_ns, c.frame_id) for c in clouds] == [
        (0, 1_000_000_001, "lidar"), (1, 2_500_000_000, "lidar")]
    assert all(isinstance(c, BagCloud) for c in clouds)
    np.testing.assert_array_equal(clouds[0].points, p0.astype(np.float32))
    np.testing.assert_array_equal(clouds[0].normals, n0.astype(np.float32))
    np.testing.assert_allclose(clouds[0].points, p0, rtol=1e-6, atol=1e-6)
    assert clouds[1].normals is None
    np.testing.assert_array_equal(clouds[1].points, np.delete(p1, 4, axis=0).astype(np.float32))
    # Nothing but the bag is left beside it.
    assert os.listdir(tmp_path) == [path.name]


def test_ros2_storage_file_is_readable_directly(tmp_path):
    points, _ = _cloud(5, 4)
    write_bag_clouds(tmp_path / "b", [(7, points, None)], format="ros2_mcap")
    assert sorted(os.listdir(tmp_path / "b")) == ["b.mcap", "metadata.yaml"]
    (cloud,) = read_bag_clouds(tmp_path / "b" / "b.mcap")
    assert cloud.stamp_ns == 7 and cloud.points.shape == (5, 3)


@pytest.fixture
def multi_topic_bag(tmp_path):
    """An MCAP bag with two PointCloud2 topics and a string topic."""
    path = tmp_path / "multi"
    pts, _ = _cloud(3, 5)
    with Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        front = writer.add_connection("/front", POINTCLOUD2, typestore=ROS2)
        rear = writer.add_connection("/rear", POINTCLOUD2, typestore=ROS2)
        chat = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=ROS2)
        for i, conn in enumerate((front, rear, front)):
            msg = array_to_pointcloud2(pts * (i + 1), stamp_ns=i, typestore=ROS2)
            writer.write(conn, 10 + i, ROS2.serialize_cdr(msg, POINTCLOUD2))
        text = ROS2.types["std_msgs/msg/String"](data="hi")
        writer.write(chat, 5, ROS2.serialize_cdr(text, "std_msgs/msg/String"))
    return path


def test_topic_selection(multi_topic_bag, tmp_path):
    assert bag_topics(multi_topic_bag) == {
        "/chatter": "std_msgs/msg/String", "/front": POINTCLOUD2, "/rear": POINTCLOUD2}
    with pytest.raises(BagError, match=r"2 PointCloud2 topics.*\['/front', '/rear'\]"):
        read_bag_clouds(multi_topic_bag)
    front = list(read_bag_clouds(multi_topic_bag, topic="/front"))
    assert [(c.index, c.stamp_ns) for c in front] == [(0, 0), (1, 2)]
    assert [len(c.points) for c in read_bag_clouds(multi_topic_bag, "/rear")] == [3]
    with pytest.raises(BagError, match=r"'/lidar' is not in .*'/chatter'.*'/front'"):
        read_bag_clouds(multi_topic_bag, topic="/lidar")
    with pytest.raises(BagError, match=r"'/chatter' .* std_msgs/msg/String, not sensor_msgs"):
        read_bag_clouds(multi_topic_bag, topic="/chatter")
    # A single PointCloud2 topic is picked by itself, whatever its name.
    single = write_bag_clouds(tmp_path / "one.bag", [(1, np.zeros((2, 3)), None)],
                              topic="/velodyne_points", format="ros1")
    assert [c.points.shape for c in read_bag_clouds(single)] == [(2, 3)]


def test_no_pointcloud_topic(tmp_path):
    path = tmp_path / "strings"
    with Writer2(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        writer.add_connection("/chatter", "std_msgs/msg/String", typestore=ROS2)
    with pytest.raises(BagError, match="no PointCloud2 topic"):
        read_bag_clouds(path)


def test_read_errors(tmp_path):
    with pytest.raises(BagError, match="bag not found"):
        bag_topics(tmp_path / "missing.bag")
    with pytest.raises(BagError, match="bag not found"):
        read_bag_clouds(tmp_path / "missing_folder")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(BagError, match="not a readable ROS 1 bag"):
        read_bag_clouds(junk)
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(BagError, match="not a readable ROS 2 bag"):
        bag_topics(text)
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="not a readable ROS 2 bag"):
        bag_topics(tmp_path / "empty")


def test_write_refuses_existing_path_and_bad_names(tmp_path):
    one = [(0, np.zeros((1, 3)), None)]
    existing = tmp_path / "old.bag"
    existing.write_bytes(b"keep me")
    with pytest.raises(BagError, match="exists already"):
        write_bag_clouds(existing, one, format="ros1")
    assert existing.read_bytes() == b"keep me"
    (tmp_path / "folder").mkdir()
    with pytest.raises(BagError, match="exists already"):
        write_bag_clouds(tmp_path / "folder", one, format="ros2_sqlite3")
    with pytest.raises(BagError, match=r"\*\.bag"):
        write_bag_clouds(tmp_path / "x.db", one, format="ros1")
    with pytest.raises(BagError, match="must not be named"):
        write_bag_clouds(tmp_path / "y.bag", one, format="ros2_mcap")
    with pytest.raises(BagError, match="unknown bag format 'ros3'"):
        write_bag_clouds(tmp_path / "z", one, format="ros3")
    assert sorted(os.listdir(tmp_path)) == ["folder", "old.bag"]


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_failed_write_leaves_nothing(tmp_path, fmt):
    def clouds():
        yield 0, np.zeros((4, 3)), None
        yield 1, np.zeros((4, 2)), None  # malformed: aborts the write

    path = tmp_path / FORMATS[fmt]
    with pytest.raises(BagError, match=r"cloud 1: points must be an \(n, 3\)"):
        write_bag_clouds(path, clouds(), format=fmt)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("fmt", ["ros1", "ros2_mcap"])
def test_path_appearing_during_write_is_not_overwritten(tmp_path, fmt):
    path = tmp_path / FORMATS[fmt]

    def clouds():
        yield 0, np.zeros((4, 3)), None
        # Someone else creates the target while we are still writing.
        if fmt == "ros1":
            path.write_bytes(b"theirs")
        else:
            path.mkdir()
        yield 1, np.zeros((4, 3)), None

    with pytest.raises(BagError, match="appeared while writing"):
        write_bag_clouds(path, clouds(), format=fmt)
    if fmt == "ros1":
        assert path.read_bytes() == b"theirs"
    else:
        assert os.listdir(path) == []
    assert os.listdir(tmp_path) == [path.name]
