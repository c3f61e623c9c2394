"""Writing MCAP logs for the tests: a synthetic sequence as colour and depth images,
camera info, and transforms with a moving base and a fixed camera mount, as ROS 2
messages (`mcap-ros2-support`; the message definitions are the standard ROS 2 ones) or
as Foxglove protobuf messages (`mcap-protobuf-support`, `foxglove-schemas-protobuf`)."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from helpers import rotation_to_quaternion

SEP = "=" * 80
TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"


def _msgdef(body: str, *deps: str) -> str:
    return "\n".join([body, *(f"{SEP}\n{d}" for d in deps)])


IMAGE = _msgdef(
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\n"
    "uint8[] data",
    HEADER,
    TIME,
)
COMPRESSED_IMAGE = _msgdef("std_msgs/Header header\nstring format\nuint8[] data", HEADER, TIME)
CAMERA_INFO = _msgdef(
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\n"
    "float64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi",
    HEADER,
    TIME,
    "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify",
)
VECTOR3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z"
QUATERNION = "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1"
TF_MESSAGE = _msgdef(
    "geometry_msgs/TransformStamped[] transforms",
    "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
    "geometry_msgs/Transform transform",
    HEADER,
    TIME,
    "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation",
    VECTOR3,
    QUATERNION,
)
POSE_STAMPED = _msgdef(
    "std_msgs/Header header\ngeometry_msgs/Pose pose",
    HEADER,
    TIME,
    "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z",
    QUATERNION,
)

POINT = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z"
ODOMETRY = _msgdef(
    "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
    "geometry_msgs/TwistWithCovariance twist",
    HEADER,
    TIME,
    "MSG: geometry_msgs/PoseWithCovariance\ngeometry_msgs/Pose pose\nfloat64[36] covariance",
    "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    POINT,
    QUATERNION,
    "MSG: geometry_msgs/TwistWithCovariance\ngeometry_msgs/Twist twist\nfloat64[36] covariance",
    "MSG: geometry_msgs/Twist\ngeometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
    VECTOR3,
)

T0 = 1_700_000_000_000_000_000  # ns


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _transform(m: np.ndarray) -> dict:
    qx, qy, qz, qw = rotation_to_quaternion(m[:3, :3])
    t = m[:3, 3]
    return {"translation": {"x": t[0], "y": t[1], "z": t[2]}, "rotation": {"x": qx, "y": qy, "z": qz, "w": qw}}


# The camera's mount on the robot base: 0.3 m ahead, 1.2 m up, looking along the base's x.
MOUNT = np.array([[0.0, 0.0, 1.0, 0.3], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.2], [0.0, 0.0, 0.0, 1.0]])


def write_ros2_log(
    path: Path,
    sequence,
    color_encoding: str = "rgb8",
    depth_encoding: str = "16UC1",
    color_offset_ns: int = 3_000_000,
    row_padding: int = 0,
    pose_topic: str | None = None,
    compression: str = "zstd",
    chunk_size: int = 1 << 20,
) -> list[int]:
    """Writes `sequence` (its frames, 30 Hz) to `path`; returns the depth stamps (ns).
    Poses go on /tf (world -> base_link, moving) and /tf_static (base_link -> camera
    mount), or, with `pose_topic` "pose" or "odometry", on /camera/pose as PoseStamped
    or on /odom as Odometry."""
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    stamps = []
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=kinds[compression])
        image = w.register_msgdef("sensor_msgs/msg/Image", IMAGE)
        packed = w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_IMAGE)
        info = w.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO)
        tf = w.register_msgdef("tf2_msgs/msg/TFMessage", TF_MESSAGE)
        pose_schema = None
        if pose_topic == "pose":
            pose_schema = w.register_msgdef("geometry_msgs/msg/PoseStamped", POSE_STAMPED)
        elif pose_topic == "odometry":
            pose_schema = w.register_msgdef("nav_msgs/msg/Odometry", ODOMETRY)
        cam = "camera_color_optical_frame"
        if not pose_topic:
            mount = {"header": {"stamp": _stamp(T0), "frame_id": "base_link"}, "child_frame_id": cam,
                     "transform": _transform(MOUNT)}  # fmt: skip
            w.write_message("/tf_static", tf, {"transforms": [mount]}, log_time=T0, publish_time=T0)
        for i in range(len(sequence)):
            fr = sequence[i]
            ns = T0 + round(i * 1e9 / 30)
            stamps.append(ns)
            h, wd = fr.depth.shape
            k = fr.intrinsics
            w.write_message("/camera/color/camera_info", info, {
                "header": {"stamp": _stamp(ns), "frame_id": cam}, "height": h, "width": wd,
                "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": k.ravel().tolist(),
                "r": np.eye(3).ravel().tolist(), "p": np.hstack([k, np.zeros((3, 1))]).ravel().tolist(),
                "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
            }, log_time=ns, publish_time=ns)  # fmt: skip
            if pose_topic:
                t = _transform(fr.pose)
                pose = {"position": t["translation"], "orientation": t["rotation"]}
                header = {"stamp": _stamp(ns), "frame_id": "map"}
                if pose_topic == "pose":
                    w.write_message("/camera/pose", pose_schema, {"header": header, "pose": pose}, ns, ns)
                else:
                    zero, cov = {"x": 0.0, "y": 0.0, "z": 0.0}, [0.0] * 36
                    odom = {"header": header, "child_frame_id": cam, "pose": {"pose": pose, "covariance": cov},
                            "twist": {"twist": {"linear": zero, "angular": zero}, "covariance": cov}}  # fmt: skip
                    w.write_message("/odom", pose_schema, odom, ns, ns)
            else:
                base = fr.pose @ np.linalg.inv(MOUNT)
                moving = {"header": {"stamp": _stamp(ns), "frame_id": "world"}, "child_frame_id": "base_link",
                          "transform": _transform(base)}  # fmt: skip
                w.write_message("/tf", tf, {"transforms": [moving]}, log_time=ns, publish_time=ns)
            header = {"stamp": _stamp(ns), "frame_id": cam}
            if depth_encoding.startswith("compressedDepth"):
                # "compressedDepth[ 32FC1][ rvl]": image_transport's layout, see compressed_depth().
                fmt = "32FC1" if "32FC1" in depth_encoding else "16UC1"
                codec = "rvl" if "rvl" in depth_encoding else "png"
                data = compressed_depth(fr.depth, fmt, codec)
                message = {"header": header, "format": f"{fmt}; compressedDepth {codec}", "data": data}
                w.write_message("/camera/depth/image_rect_raw/compressedDepth", packed, message, ns, ns)
            else:
                depth = _depth_bytes(fr.depth, depth_encoding)
                bpp = 2 if depth_encoding == "16UC1" else 4
                w.write_message("/camera/depth/image_rect_raw", image, {
                    "header": header, "height": h, "width": wd,
                    "encoding": depth_encoding, "is_bigendian": 0, "step": wd * bpp, "data": depth,
                }, log_time=ns, publish_time=ns)  # fmt: skip
            cns = ns + color_offset_ns
            cheader = {"stamp": _stamp(cns), "frame_id": cam}
            if color_encoding in ("jpeg", "png"):
                data = _png(fr.color) if color_encoding == "png" else _jpeg(fr.color)
                fmt = f"rgb8; {color_encoding} compressed bgr8"
                w.write_message("/camera/color/image_raw/compressed", packed,
                                {"header": cheader, "format": fmt, "data": data}, cns, cns)  # fmt: skip
            else:
                colour, step = _color_bytes(fr.color, color_encoding, row_padding)
                w.write_message("/camera/color/image_raw", image, {
                    "header": cheader, "height": h, "width": wd,
                    "encoding": color_encoding, "is_bigendian": 0, "step": step, "data": colour,
                }, log_time=cns, publish_time=cns)  # fmt: skip
        w.finish()
    return stamps


# image_transport's default quantisation of inverse depth for 32FC1 (depth_max 10 m,
# depth_quantization 100): q = A / depth + B.
QUANT_A = 100.0 * (100.0 + 1.0)
QUANT_B = 1.0 - QUANT_A / 10.0


def _inverse_depth(depth: np.ndarray) -> np.ndarray:
    return np.where(depth > 0, np.round(QUANT_A / np.maximum(depth, 1e-6) + QUANT_B), 0).astype(np.uint16)


def quantised_depth(depth: np.ndarray) -> np.ndarray:
    """What a 32FC1 compressedDepth image decodes to: depth through the uint16 quantisation."""
    q = _inverse_depth(depth)
    qa, qb = np.float32(QUANT_A), np.float32(QUANT_B)
    return np.where(q > 0, qa / (q.astype(np.float32) - qb), 0).astype(np.float32)


def compressed_depth(depth: np.ndarray, fmt: str, codec: str) -> bytes:
    """image_transport's compressedDepth payload: a 12-byte header (format int32, A and B
    float32), then the 16-bit image (mm for 16UC1, quantised inverse depth for 32FC1) as
    PNG or as RVL (width, height uint32, then the RVL words)."""
    if fmt == "32FC1":
        pixels = _inverse_depth(depth)
        header = struct.pack("<iff", 0, QUANT_A, QUANT_B)
    else:
        pixels = np.round(depth * 1000.0).astype(np.uint16)
        header = bytes(12)
    if codec == "png":
        return header + _png(pixels)
    h, w = pixels.shape
    return header + struct.pack("<II", w, h) + rvl_encode(pixels.ravel())


def rvl_encode(values: np.ndarray) -> bytes:
    """RVL (Wilson 2017): runs of zeros and non-zeros, lengths and zigzag deltas as
    variable-length 3-bit groups in nibbles (top bit: more follow), packed 8 to a 32-bit
    little-endian word, most significant nibble first."""
    nibbles: list[int] = []

    def vle(value: int) -> None:
        while True:
            group, value = value & 7, value >> 3
            nibbles.append(group | (8 if value else 0))
            if not value:
                return

    values = [int(v) for v in values]
    i, previous = 0, 0
    while i < len(values):
        start = i
        while i < len(values) and values[i] == 0:
            i += 1
        vle(i - start)
        start = i
        while i < len(values) and values[i] != 0:
            i += 1
        vle(i - start)
        for v in values[start:i]:
            delta = v - previous
            vle((delta << 1) ^ (delta >> 31))
            previous = v
    nibbles += [0] * (-len(nibbles) % 8)
    words = [sum(n << (28 - 4 * k) for k, n in enumerate(nibbles[j : j + 8])) for j in range(0, len(nibbles), 8)]
    return struct.pack(f"<{len(words)}I", *words)


def _png(pixels: np.ndarray) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format="PNG")
    return buf.getvalue()


def _jpeg(rgb: np.ndarray) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def _depth_bytes(depth: np.ndarray, encoding: str) -> bytes:
    if encoding == "16UC1":
        return np.round(depth * 1000.0).astype("<u2").tobytes()
    return np.where(depth > 0, depth, np.nan).astype("<f4").tobytes()


def _color_bytes(rgb: np.ndarray, encoding: str, padding: int) -> tuple[bytes, int]:
    if encoding == "bgr8":
        px = rgb[..., ::-1]
    elif encoding == "rgba8":
        px = np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=2)
    else:
        px = rgb
    h, w = px.shape[:2]
    rows = px.reshape(h, -1)
    rows = np.hstack([rows, np.zeros((h, padding), np.uint8)])
    return rows.tobytes(), rows.shape[1]


def write_raw_messages(path: Path, messages: list[tuple[str, str, bytes]]) -> None:
    """A log of (topic, ROS 2 type, CDR payload) messages, payloads written as given."""
    from mcap.writer import Writer

    definitions = {"sensor_msgs/msg/Image": IMAGE, "sensor_msgs/msg/CameraInfo": CAMERA_INFO}
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        channels = {}
        for i, (topic, kind, payload) in enumerate(messages):
            if topic not in channels:
                schema = w.register_schema(kind, "ros2msg", definitions[kind].encode())
                channels[topic] = w.register_channel(topic, "cdr", schema)
            w.add_message(channels[topic], log_time=T0 + i, data=payload, publish_time=T0 + i)
        w.finish()


def write_foxglove_log(path: Path, sequence, compressed: bool = False) -> None:
    """`sequence` as foxglove.RawImage (rgb8, 16UC1) or foxglove.CompressedImage (png)
    colour and depth, foxglove.CameraCalibration, and foxglove.FrameTransform on /tf:
    world -> base_link per frame, base_link -> the camera once."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from google.protobuf.timestamp_pb2 import Timestamp
    from mcap_protobuf.writer import Writer

    def stamp(ns: int) -> Timestamp:
        return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)

    def transform(parent: str, child: str, m: np.ndarray, ns: int) -> FrameTransform:
        t = _transform(m)
        return FrameTransform(timestamp=stamp(ns), parent_frame_id=parent, child_frame_id=child,
                              translation=t["translation"], rotation=t["rotation"])  # fmt: skip

    cam = "camera"
    with open(path, "wb") as f:
        w = Writer(f)
        w.write_message("/tf", transform("base_link", cam, MOUNT, T0), T0, T0)
        for i in range(len(sequence)):
            fr = sequence[i]
            ns = T0 + round(i * 1e9 / 30)
            h, wd = fr.depth.shape
            k = fr.intrinsics.ravel().tolist()
            w.write_message("/camera/calibration", CameraCalibration(timestamp=stamp(ns), frame_id=cam, width=wd,
                            height=h, distortion_model="plumb_bob", D=[0.0] * 5, K=k), ns, ns)  # fmt: skip
            w.write_message("/tf", transform("world", "base_link", fr.pose @ np.linalg.inv(MOUNT), ns), ns, ns)
            mm = np.round(fr.depth * 1000.0).astype(np.uint16)
            if compressed:
                w.write_message("/camera/depth", CompressedImage(timestamp=stamp(ns), frame_id=cam,
                                format="16UC1; compressedDepth png", data=bytes(12) + _png(mm)), ns, ns)  # fmt: skip
                w.write_message("/camera/color", CompressedImage(timestamp=stamp(ns), frame_id=cam, format="png",
                                data=_png(fr.color)), ns, ns)  # fmt: skip
            else:
                w.write_message("/camera/depth", RawImage(timestamp=stamp(ns), frame_id=cam, width=wd, height=h,
                                encoding="16UC1", step=2 * wd, data=mm.astype("<u2").tobytes()), ns, ns)  # fmt: skip
                w.write_message("/camera/color", RawImage(timestamp=stamp(ns), frame_id=cam, width=wd, height=h,
                                encoding="rgb8", step=3 * wd, data=fr.color.tobytes()), ns, ns)  # fmt: skip
        w.finish()
