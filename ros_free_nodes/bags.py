"""Recorded point clouds in ROS bags, read and written without ROS.

This module decodes and encodes ``sensor_msgs/msg/PointCloud2`` messages as
numpy arrays and reads or writes them in ROS 1 bags (``.bag`` files) and
ROS 2 bags (folders with an MCAP or sqlite3 storage file). Everything goes
through the pure-Python `rosbags <https://pypi.org/project/rosbags/>`_
library, so no ROS installation is needed.

Conventions
-----------
* Points and normals are ``(n, 3)`` float64 arrays on the numpy side and
  FLOAT32 fields on the message side (what PCL and most drivers publish).
* Normals use the PCL field names ``normal_x``, ``normal_y``, ``normal_z``.
* Time stamps are integer nanoseconds since the epoch.
* Message type names are the normalised ``pkg/msg/Type`` form for both ROS
  versions (rosbags maps ROS 1's ``sensor_msgs/PointCloud2`` onto it).

Examples
--------
Write a ROS 2 MCAP bag folder ``scan/`` and read it back:

>>> write_bag_clouds("scan", [(0, pts, None)])  # doctest: +SKIP
>>> for cloud in read_bag_clouds("scan"):  # doctest: +SKIP
...     print(cloud.index, cloud.stamp_ns, cloud.points.shape)
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "POINTCLOUD2",
    "WRITE_FORMATS",
    "BagCloud",
    "BagError",
    "array_to_pointcloud2",
    "bag_topics",
    "pointcloud2_to_array",
    "read_bag_clouds",
    "write_bag_clouds",
]

logger = logging.getLogger(__name__)

#: Normalised message type name of point clouds, as rosbags reports it.
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
_POINTCLOUD2_NAMES = frozenset({POINTCLOUD2, "sensor_msgs/PointCloud2"})

#: Bag formats :func:`write_bag_clouds` can produce.
WRITE_FORMATS = ("ros1", "ros2_mcap", "ros2_sqlite3")

# rosbag2 metadata version written; rosbags (>= 0.10.3) writes 8 or 9.
_ROSBAG2_VERSION = 9

# sensor_msgs/PointField datatype constants.
_DATATYPE_NAMES = {
    1: "INT8",
    2: "UINT8",
    3: "INT16",
    4: "UINT16",
    5: "INT32",
    6: "UINT32",
    7: "FLOAT32",
    8: "FLOAT64",
}
_FLOAT_DTYPES = {7: "f4", 8: "f8"}
_FLOAT32 = 7

_XYZ = ("x", "y", "z")
_NORMALS = ("normal_x", "normal_y", "normal_z")


class BagError(ValueError):
    """A bag or a point-cloud message cannot be read or written as asked."""


@dataclass(frozen=True)
class BagCloud:
    """One point cloud read from a bag.

    Attributes
    ----------
    index : int
        Position of the message on its topic, from 0, in timestamp order.
    stamp_ns : int
        The message's ``header.stamp`` in nanoseconds (acquisition time, not
        the time the recorder logged it).
    frame_id : str
        The message's ``header.frame_id``.
    points : numpy.ndarray
        ``(n, 3)`` float64 coordinates; points with a non-finite coordinate
        have been dropped.
    normals : numpy.ndarray or None
        ``(n, 3)`` float64 normals matching ``points``, or None when the
        message has no ``normal_x/normal_y/normal_z`` fields.
    """

    index: int
    stamp_ns: int
    frame_id: str
    points: np.ndarray
    normals: np.ndarray | None


# --------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------


def _field_dtype(field: Any, big_endian: bool) -> np.dtype:
    datatype = int(field.datatype)
    if datatype not in _FLOAT_DTYPES:
        name = _DATATYPE_NAMES.get(datatype, "unknown")
        raise BagError(
            f"PointCloud2 field {field.name!r} has datatype {datatype} ({name}); "
            "only FLOAT32 (7) and FLOAT64 (8) are supported for coordinates and normals"
        )
    return np.dtype((">" if big_endian else "<") + _FLOAT_DTYPES[datatype])


def _message_bytes(data: Any) -> np.ndarray:
    if isinstance(data, (bytes, bytearray, memoryview)):
        return np.frombuffer(data, dtype=np.uint8)
    arr = np.asarray(data)
    if arr.dtype != np.uint8:
        arr = arr.astype(np.uint8)
    return arr.reshape(-1)


def pointcloud2_to_array(msg: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """Decode a ``sensor_msgs/msg/PointCloud2`` message into numpy arrays.

    Parameters
    ----------
    msg : object
        A deserialised PointCloud2 message (as produced by rosbags, or any
        object with the same attributes: ``height``, ``width``, ``fields``,
        ``is_bigendian``, ``point_step``, ``row_step``, ``data``). Any
        ``point_step``/``row_step`` padding and any ``height x width`` layout
        are accepted; fields other than coordinates and normals (``rgb``,
        ``intensity``, ...) are ignored.

    Returns
    -------
    points : numpy.ndarray
        ``(n, 3)`` float64 array of the points whose x, y and z are all
        finite, in row-major order (organised clouds come out unorganised).
    normals : numpy.ndarray or None
        ``(n, 3)`` float64 array from the ``normal_x``, ``normal_y`` and
        ``normal_z`` fields (PCL convention) for the same points, or None if
        the message does not have all three.

    Raises
    ------
    BagError
        If a field x, y or z is missing, a coordinate or normal field is not
        FLOAT32/FLOAT64, a field does not fit in ``point_step``, the data
        length does not match ``height * row_step``, or a message marked
        ``is_dense`` holds NaN or inf points (damaged data).
    """
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    big_endian = bool(msg.is_bigendian)
    fields: dict[str, Any] = {}
    for field in msg.fields:
        fields.setdefault(str(field.name), field)

    missing = [name for name in _XYZ if name not in fields]
    if missing:
        raise BagError(
            f"PointCloud2 has no field(s) {', '.join(missing)}; "
            f"fields present: {sorted(fields) or 'none'}"
        )
    wanted = list(_XYZ)
    present_normals = [name for name in _NORMALS if name in fields]
    if len(present_normals) == 3:
        wanted += list(_NORMALS)
    elif present_normals:
        logger.warning(
            "PointCloud2 has only %s of normal_x/normal_y/normal_z; ignoring normals",
            ", ".join(present_normals),
        )

    dtypes = {name: _field_dtype(fields[name], big_endian) for name in wanted}
    for name in wanted:
        offset = int(fields[name].offset)
        if offset < 0 or offset + dtypes[name].itemsize > point_step:
            raise BagError(
                f"PointCloud2 field {name!r} at offset {offset} "
                f"({dtypes[name].itemsize} bytes) does not fit in point_step {point_step}"
            )

    raw = _message_bytes(msg.data)
    n_total = height * width
    if n_total and row_step < width * point_step:
        raise BagError(
            f"PointCloud2 row_step {row_step} is smaller than width * point_step "
            f"= {width} * {point_step}"
        )
    if raw.size != height * row_step:
        raise BagError(
            f"PointCloud2 data has {raw.size} bytes but height * row_step "
            f"= {height} * {row_step} = {height * row_step}"
        )

    with_normals = len(wanted) == 6
    if n_total == 0:
        empty = np.zeros((0, 3), dtype=np.float64)
        return empty, (empty.copy() if with_normals else None)

    # Drop the row padding, then read each field through a strided view.
    rows = raw.reshape(height, row_step)[:, : width * point_step]
    packed = np.ascontiguousarray(rows).reshape(n_total, point_step)
    struct = np.dtype(
        {
            "names": wanted,
            "formats": [dtypes[name] for name in wanted],
            "offsets": [int(fields[name].offset) for name in wanted],
            "itemsize": point_step,
        }
    )
    records = packed.view(struct).reshape(n_total)
    points = np.stack([records[name].astype(np.float64) for name in _XYZ], axis=1)
    keep = np.isfinite(points).all(axis=1)
    if not keep.all() and bool(getattr(msg, "is_dense", False)):
        # is_dense promises no invalid point: NaN or inf here is damage (a bag has no checksum to tell)
        raise BagError(
            f"PointCloud2 is marked is_dense but {n_total - int(keep.sum())} of {n_total} points are NaN or "
            "inf: the message is damaged"
        )
    points = points[keep]
    normals = None
    if with_normals:
        normals = np.stack([records[name].astype(np.float64) for name in _NORMALS], axis=1)[keep]
    if not keep.all():
        logger.debug("dropped %d of %d non-finite points", n_total - int(keep.sum()), n_total)
    return points, normals


def _as_xyz(name: str, values: Any) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise BagError(f"{name} must be an (n, 3) array, got shape {arr.shape}")
    return arr


def _check_stamp(stamp_ns: Any) -> int:
    if isinstance(stamp_ns, (bool, np.bool_)) or not isinstance(stamp_ns, (int, np.integer)):
        raise BagError(f"stamp_ns must be an integer number of nanoseconds, got {stamp_ns!r}")
    if stamp_ns < 0:
        raise BagError(f"stamp_ns must be >= 0, got {stamp_ns}")
    return int(stamp_ns)


def array_to_pointcloud2(
    points: Any,
    normals: Any = None,
    *,
    frame_id: str = "map",
    stamp_ns: int = 0,
    typestore: Any,
) -> Any:
    """Build a ``sensor_msgs/msg/PointCloud2`` message from numpy arrays.

    Parameters
    ----------
    points : array_like
        ``(n, 3)`` coordinates; stored as FLOAT32 fields ``x, y, z``.
    normals : array_like, optional
        ``(n, 3)`` normals; stored as FLOAT32 fields ``normal_x, normal_y,
        normal_z`` after the coordinates.
    frame_id : str, default "map"
        ``header.frame_id``.
    stamp_ns : int, default 0
        ``header.stamp`` in nanoseconds since the epoch.
    typestore : rosbags.typesys.store.Typestore
        The type store whose message classes to use:
        ``get_typestore(Stores.ROS1_NOETIC)`` for ROS 1 bags (its Header has
        ``seq``), ``get_typestore(Stores.ROS2_HUMBLE)`` (or another ROS 2
        store) for ROS 2 bags.

    Returns
    -------
    object
        The message (height 1, width n, little-endian, ``is_dense`` unless
        a point is NaN or inf),
        ready for ``typestore.serialize_cdr`` or ``typestore.serialize_ros1``.

    Raises
    ------
    BagError
        If the arrays are not ``(n, 3)``, their lengths differ, the stamp is
        not a non-negative integer, or the type store lacks PointCloud2.
    """
    pts = _as_xyz("points", points)
    nrm = None if normals is None else _as_xyz("normals", normals)
    if nrm is not None and len(nrm) != len(pts):
        raise BagError(f"normals has {len(nrm)} rows but points has {len(pts)}")
    stamp = _check_stamp(stamp_ns)
    try:
        cloud_cls = typestore.types[POINTCLOUD2]
        field_cls = typestore.types["sensor_msgs/msg/PointField"]
        header_cls = typestore.types["std_msgs/msg/Header"]
        time_cls = typestore.types["builtin_interfaces/msg/Time"]
    except (AttributeError, KeyError) as err:
        raise BagError(f"typestore has no {err} message type; use a ROS 1 or ROS 2 store") from None

    names = list(_XYZ) + (list(_NORMALS) if nrm is not None else [])
    values = pts if nrm is None else np.hstack([pts, nrm])
    data = np.ascontiguousarray(values, dtype="<f4")
    point_step = 4 * len(names)
    fields = [
        field_cls(name=name, offset=4 * i, datatype=_FLOAT32, count=1)
        for i, name in enumerate(names)
    ]
    time = time_cls(sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000)
    header_args: dict[str, Any] = {"stamp": time, "frame_id": str(frame_id)}
    if "seq" in {f.name for f in dataclasses.fields(header_cls)}:  # ROS 1 Header
        header_args["seq"] = 0
    return cloud_cls(
        header=header_cls(**header_args),
        height=1,
        width=len(pts),
        fields=fields,
        is_bigendian=False,
        point_step=point_step,
        row_step=point_step * len(pts),
        data=data.view(np.uint8).reshape(-1),
        is_dense=bool(np.isfinite(data[:, :3]).all()),
    )


# --------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------


def _reader_path(path: Path) -> Path:
    """Map a path onto what rosbags' AnyReader expects."""
    if not path.exists():
        raise BagError(f"bag not found: {path}")
    # A storage file inside a ROS 2 bag folder: read the folder, which has
    # the metadata (and possibly more storage files).
    if path.is_file() and path.suffix in {".mcap", ".db3"}:
        if (path.parent / "metadata.yaml").is_file():
            return path.parent
    return path


def _open_reader(path: str | os.PathLike[str]) -> Any:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    bag = _reader_path(Path(path))
    is_ros1 = bag.suffix == ".bag"  # AnyReader's own rule
    # Used only for bags that embed no message definitions (older rosbag2).
    default = get_typestore(Stores.ROS1_NOETIC if is_ros1 else Stores.ROS2_HUMBLE)
    kind = "ROS 1 bag (.bag file)" if is_ros1 else "ROS 2 bag (folder with metadata.yaml, or .mcap/.db3)"
    try:
        reader = AnyReader([bag], default_typestore=default)
        reader.open()
    # Not only rosbags' ReaderErrors: garbage in a .bag file surfaces as
    # UnicodeDecodeError or struct.error from the rosbag1 reader.
    except Exception as err:
        detail = str(err) or type(err).__name__
        if len(detail) > 300:
            detail = detail[:300] + "..."
        raise BagError(f"{path} is not a readable {kind}: {detail}") from err
    return reader


def bag_topics(path: str | os.PathLike[str]) -> dict[str, str]:
    """List the topics of a bag.

    Parameters
    ----------
    path : str or os.PathLike
        A ROS 1 ``.bag`` file, a ROS 2 bag folder, or a ROS 2 storage file
        (``.mcap``/``.db3``).

    Returns
    -------
    dict of str to str
        Topic name to message type (normalised, e.g.
        ``"sensor_msgs/msg/PointCloud2"`` for ROS 1 bags too), sorted by
        topic. A topic recorded with several types maps to their sorted
        names joined by ``"|"``.

    Raises
    ------
    BagError
        If the path does not exist or is not a bag.
    """
    reader = _open_reader(path)
    try:
        return _topics(reader)
    finally:
        reader.close()


def _topics(reader: Any) -> dict[str, str]:
    types: dict[str, set[str]] = {}
    for conn in reader.connections:
        types.setdefault(conn.topic, set()).add(conn.msgtype)
    return {topic: "|".join(sorted(types[topic])) for topic in sorted(types)}


def _select_topic(path: Any, topics: dict[str, str], topic: str | None) -> str:
    clouds = [name for name, typ in topics.items() if typ in _POINTCLOUD2_NAMES]
    if topic is None:
        if len(clouds) != 1:
            what = "no PointCloud2 topic" if not clouds else f"{len(clouds)} PointCloud2 topics"
            raise BagError(
                f"{path} has {what}; pass topic= to choose. "
                f"PointCloud2 topics: {clouds}; all topics: {topics}"
            )
        return clouds[0]
    if topic not in topics:
        raise BagError(f"topic {topic!r} is not in {path}; topics: {topics}")
    if topic not in clouds:
        raise BagError(
            f"topic {topic!r} in {path} has type {topics[topic]}, not {POINTCLOUD2}; "
            f"PointCloud2 topics: {clouds}"
        )
    return topic


def read_bag_clouds(path: str | os.PathLike[str], topic: str | None = None) -> Iterator[BagCloud]:
    """Read the point clouds recorded on one topic of a bag.

    Parameters
    ----------
    path : str or os.PathLike
        A ROS 1 ``.bag`` file or a ROS 2 bag (a folder with
        ``metadata.yaml`` and sqlite3 ``.db3`` or MCAP ``.mcap`` storage, or
        one such storage file).
    topic : str, optional
        The topic to read. By default, the bag's only PointCloud2 topic.

    Returns
    -------
    iterator of BagCloud
        One per message, in the order of the bag's record timestamps. The
        bag is checked when this function is called and read lazily (and
        opened again) as the iterator is consumed.

    Raises
    ------
    BagError
        Raised by the call if the path is missing or not a bag, ``topic`` is
        absent (the message lists the topics there are) or not PointCloud2,
        or ``topic`` is None and the bag has no or several PointCloud2
        topics (the message lists them); raised while iterating if a message
        cannot be decoded.
    """
    reader = _open_reader(path)
    try:
        chosen = _select_topic(path, _topics(reader), topic)
    finally:
        reader.close()
    return _iter_clouds(path, chosen)


def _iter_clouds(path: str | os.PathLike[str], topic: str) -> Iterator[BagCloud]:
    reader = _open_reader(path)
    try:
        connections = [c for c in reader.connections if c.topic == topic]
        logger.debug("reading %s from %s", topic, path)
        for index, (conn, _log_ns, raw) in enumerate(reader.messages(connections=connections)):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                points, normals = pointcloud2_to_array(msg)
            except BagError as err:
                raise BagError(f"{path} {topic} message {index}: {err}") from err
            except Exception as err:  # rosbags' deserialisation errors
                raise BagError(f"{path} {topic} message {index} cannot be decoded: {err}") from err
            stamp = msg.header.stamp
            yield BagCloud(
                index=index,
                stamp_ns=int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec),
                frame_id=str(msg.header.frame_id),
                points=points,
                normals=normals,
            )
    finally:
        reader.close()


# --------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------


def _check_write_path(path: Path, format: str) -> None:
    if format not in WRITE_FORMATS:
        raise BagError(f"unknown bag format {format!r}; choose one of {list(WRITE_FORMATS)}")
    if path.exists() or path.is_symlink():
        raise BagError(f"{path} exists already; refusing to overwrite it")
    if format == "ros1" and path.suffix != ".bag":
        raise BagError(f"a ROS 1 bag must be a file named *.bag, got {path}")
    if format != "ros1" and path.suffix == ".bag":
        raise BagError(
            f"{path}: a ROS 2 bag is a folder and must not be named *.bag "
            "(readers take *.bag for ROS 1)"
        )


def _move_into_place(tmp: Path, path: Path) -> None:
    """Rename ``tmp`` onto ``path`` without overwriting anything there."""
    if tmp.is_dir():
        # rename(2) refuses a non-empty target folder and a file target.
        if path.exists() or path.is_symlink():
            raise BagError(f"{path} appeared while writing; refusing to overwrite it")
        try:
            os.rename(tmp, path)
        except OSError as err:
            raise BagError(f"{path} appeared while writing; refusing to overwrite it") from err
        return
    try:
        os.link(tmp, path)  # atomic and fails if path exists
    except FileExistsError:
        raise BagError(f"{path} appeared while writing; refusing to overwrite it") from None
    except OSError:  # no hard links on this file system
        if path.exists() or path.is_symlink():
            raise BagError(f"{path} appeared while writing; refusing to overwrite it") from None
        os.rename(tmp, path)
    else:
        tmp.unlink()


def _fsync(path: Path) -> None:
    targets = sorted(path.rglob("*")) if path.is_dir() else [path]
    for target in targets:
        if target.is_file():
            fd = os.open(target, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # not possible on every platform; durability only
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_bag_clouds(
    path: str | os.PathLike[str],
    clouds: Iterable[tuple[int, Any, Any]],
    *,
    topic: str = "/points",
    frame_id: str = "map",
    format: str = "ros2_mcap",
) -> Path:
    """Write point clouds to a new bag, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Where the bag goes: a ``*.bag`` file for ``"ros1"``, a folder (not
        named ``*.bag``) for the ROS 2 formats. It must not exist. Missing
        parent folders are created.
    clouds : iterable of (int, array_like, array_like or None)
        ``(stamp_ns, points, normals)`` per message; ``points`` and
        ``normals`` are ``(n, 3)``, stored as FLOAT32. ``stamp_ns`` is used
        for both ``header.stamp`` and the bag's record time. Consumed lazily.
    topic : str, default "/points"
        Topic name.
    frame_id : str, default "map"
        ``header.frame_id`` of every message.
    format : {"ros2_mcap", "ros1", "ros2_sqlite3"}
        ``"ros1"``: ROS 1 bag v2.0 (noetic types). ``"ros2_mcap"`` /
        ``"ros2_sqlite3"``: rosbag2 folder (humble types, metadata version
        9) with one ``<name>.mcap`` or ``<name>.db3`` storage file.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    BagError
        If ``path`` exists, its name does not suit the format, the format is
        unknown, or a cloud is malformed. On any error nothing is left at
        ``path``: the bag is written in a hidden temporary folder beside it
        and renamed into place only when complete.
    """
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if not topic:
        raise BagError("topic must be a non-empty string")
    _check_write_path(path, format)
    path.parent.mkdir(parents=True, exist_ok=True)
    is_ros1 = format == "ros1"
    typestore = get_typestore(Stores.ROS1_NOETIC if is_ros1 else Stores.ROS2_HUMBLE)

    # The bag is built under its final name inside a temporary sibling
    # folder: rosbag2 names its storage file after the bag folder, so the
    # name must be right before writing. Same file system, so rename works.
    staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    tmp = staging / path.name
    count = 0
    try:
        if is_ros1:
            from rosbags.rosbag1 import Writer as Writer1

            writer: Any = Writer1(tmp)
            serialize = typestore.serialize_ros1
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer as Writer2

            plugin = StoragePlugin.MCAP if format == "ros2_mcap" else StoragePlugin.SQLITE3
            writer = Writer2(tmp, version=_ROSBAG2_VERSION, storage_plugin=plugin)
            serialize = typestore.serialize_cdr
        with writer:
            conn = writer.add_connection(topic, POINTCLOUD2, typestore=typestore)
            for item in clouds:
                try:
                    stamp_ns, points, normals = item
                except (TypeError, ValueError):
                    raise BagError(
                        f"cloud {count}: expected a (stamp_ns, points, normals) tuple"
                    ) from None
                try:
                    msg = array_to_pointcloud2(
                        points, normals, frame_id=frame_id, stamp_ns=stamp_ns, typestore=typestore
                    )
                except BagError as err:
                    raise BagError(f"cloud {count}: {err}") from err
                writer.write(conn, int(stamp_ns), serialize(msg, POINTCLOUD2))
                count += 1
        _fsync(tmp)
        _move_into_place(tmp, path)
        _fsync_dir(path.parent)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    if count == 0:
        logger.warning("wrote %s with no messages on %s", path, topic)
    logger.info("wrote %d point clouds on %s to %s (%s)", count, topic, path, format)
    return path

