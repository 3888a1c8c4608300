"""Message definitions the log reader and writer carry: ROS 2 ``.msg`` texts and JSON schemas.

rosbag2 stores a channel's schema as the ``.msg`` text of its type followed by one
section per dependency (a line of 80 ``=``, then ``MSG: pkg/Type`` and its text). Files
written by other tools sometimes carry an empty schema or drop dependency sections; the
reader then decodes with :func:`ros2_schema_text` instead (mcap-ros2-support needs every
nested type spelled out).

JSON logs use ``message_encoding="json"`` and ``schema_encoding="jsonschema"``, with the
schema names of the ROS types and fields that mirror ROS field for field (times as
``{"sec": int, "nanosec": int}``)::

    sensor_msgs/msg/JointState  {"header": {"stamp": {"sec", "nanosec"}, "frame_id"},
                                 "name": [str], "position": [float], "velocity": [float],
                                 "effort": [float]}        (an empty list: not logged)
    geometry_msgs/msg/PoseStamped {"header", "pose": {"position": {"x","y","z"},
                                 "orientation": {"x","y","z","w"}}}
    nav_msgs/msg/Odometry       {"header", "child_frame_id",
                                 "pose": {"pose": {...}, "covariance": [36 floats]},
                                 "twist": {"twist": {"linear": {"x","y","z"},
                                 "angular": {"x","y","z"}}, "covariance": [36 floats]}}
    tf2_msgs/msg/TFMessage      {"transforms": [{"header", "child_frame_id",
                                 "transform": {"translation": {"x","y","z"},
                                 "rotation": {"x","y","z","w"}}}]}
    sensor_msgs/msg/Imu         {"header", "orientation": {"x","y","z","w"},
                                 "orientation_covariance": [9 floats],
                                 "angular_velocity": {"x","y","z"},
                                 "angular_velocity_covariance": [9 floats],
                                 "linear_acceleration": {"x","y","z"},
                                 "linear_acceleration_covariance": [9 floats]}
                                 (a covariance starting with -1: that quantity is not measured)
    geometry_msgs/msg/TwistStamped {"header", "twist": {"linear": {"x","y","z"},
                                 "angular": {"x","y","z"}}}

The reader also takes JSON Odometry messages without ``twist`` (the twist is then not logged).
"""

from __future__ import annotations

import json

SEPARATOR = "=" * 80

# The .msg texts (ROS 2 Humble onwards; comments trimmed), keyed by "pkg/Type".
MSG_TEXT: dict[str, str] = {
    "builtin_interfaces/Time": (
        "# Time indicates a specific point in time, relative to a clock's 0 point.\n"
        "int32 sec\n"
        "uint32 nanosec\n"
    ),
    "std_msgs/Header": (
        "# Standard metadata for higher-level stamped data types.\n"
        "builtin_interfaces/Time stamp\n"
        "string frame_id\n"
    ),
    "sensor_msgs/JointState": (
        "# This is a message that holds data to describe the state of a set of torque controlled joints.\n"
        "std_msgs/Header header\n"
        "string[] name\n"
        "float64[] position\n"
        "float64[] velocity\n"
        "float64[] effort\n"
    ),
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Pose": "Point position\nQuaternion orientation\n",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\nPose pose\n",
    "geometry_msgs/PoseWithCovariance": "Pose pose\nfloat64[36] covariance\n",
    "geometry_msgs/Twist": "Vector3  linear\nVector3  angular\n",
    "geometry_msgs/TwistWithCovariance": "Twist twist\nfloat64[36] covariance\n",
    "geometry_msgs/Transform": "Vector3 translation\nQuaternion rotation\n",
    "geometry_msgs/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"
    ),
    "nav_msgs/Odometry": (
        "std_msgs/Header header\n"
        "string child_frame_id\n"
        "geometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist\n"
    ),
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
    "sensor_msgs/Imu": (
        "std_msgs/Header header\n"
        "geometry_msgs/Quaternion orientation\n"
        "float64[9] orientation_covariance\n"
        "geometry_msgs/Vector3 angular_velocity\n"
        "float64[9] angular_velocity_covariance\n"
        "geometry_msgs/Vector3 linear_acceleration\n"
        "float64[9] linear_acceleration_covariance\n"
    ),
    "geometry_msgs/TwistStamped": "std_msgs/Header header\nTwist twist\n",
}

# Dependencies of each top-level type, in the depth-first order rosbag2 writes them.
_DEPENDENCIES: dict[str, tuple[str, ...]] = {
    "sensor_msgs/JointState": ("std_msgs/Header", "builtin_interfaces/Time"),
    "geometry_msgs/PoseStamped": (
        "std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Pose",
        "geometry_msgs/Point", "geometry_msgs/Quaternion",
    ),
    "nav_msgs/Odometry": (
        "std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/PoseWithCovariance",
        "geometry_msgs/Pose", "geometry_msgs/Point", "geometry_msgs/Quaternion",
        "geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist", "geometry_msgs/Vector3",
    ),
    "tf2_msgs/TFMessage": (
        "geometry_msgs/TransformStamped", "std_msgs/Header", "builtin_interfaces/Time",
        "geometry_msgs/Transform", "geometry_msgs/Vector3", "geometry_msgs/Quaternion",
    ),
    "sensor_msgs/Imu": (
        "std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Quaternion", "geometry_msgs/Vector3",
    ),
    "geometry_msgs/TwistStamped": (
        "std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Twist", "geometry_msgs/Vector3",
    ),
}

# kind -> canonical "pkg/Type"
KIND_TYPE = {
    "joint_state": "sensor_msgs/JointState",
    "pose_stamped": "geometry_msgs/PoseStamped",
    "odometry": "nav_msgs/Odometry",
    "tf": "tf2_msgs/TFMessage",
    "imu": "sensor_msgs/Imu",
    "twist_stamped": "geometry_msgs/TwistStamped",
}
TYPE_KIND = {v: k for k, v in KIND_TYPE.items()}


def canonical_type(schema_name: str) -> str:
    """'sensor_msgs/msg/JointState', 'sensor_msgs/JointState', 'sensor_msgs.msg.JointState' -> 'sensor_msgs/JointState'."""
    parts = [p for p in schema_name.replace(".", "/").split("/") if p]
    if len(parts) == 3 and parts[1] == "msg":
        parts = [parts[0], parts[2]]
    return "/".join(parts)


def kind_of(schema_name: str) -> str | None:
    """The message kind this reader knows ('joint_state', 'pose_stamped', 'odometry', 'tf', 'imu',
    'twist_stamped'), or None."""
    return TYPE_KIND.get(canonical_type(schema_name))


def ros2_schema_name(kind: str) -> str:
    """'joint_state' -> 'sensor_msgs/msg/JointState' (the name rosbag2 writes)."""
    pkg, name = KIND_TYPE[kind].split("/")
    return f"{pkg}/msg/{name}"


def ros2_schema_text(kind: str) -> str:
    """The full rosbag2-style ros2msg schema text of a kind, with its dependency sections."""
    top = KIND_TYPE[kind]
    text = MSG_TEXT[top]
    for dep in _DEPENDENCIES[top]:
        text += f"{SEPARATOR}\nMSG: {dep}\n{MSG_TEXT[dep]}"
    return text


# ---------------------------------------------------------------------------------------
# JSON schemas (draft 2020-12) of the JSON equivalents.

def _obj(props: dict, required: list[str] | None = None) -> dict:
    return {"type": "object", "properties": props, "required": required or list(props)}


_NUM = {"type": "number"}
_TIME = _obj({"sec": {"type": "integer"}, "nanosec": {"type": "integer", "minimum": 0}})
_HEADER = _obj({"stamp": _TIME, "frame_id": {"type": "string"}})
_XYZ = _obj({"x": _NUM, "y": _NUM, "z": _NUM})
_QUAT = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})
_POSE = _obj({"position": _XYZ, "orientation": _QUAT})
_COV = {"type": "array", "items": _NUM, "minItems": 36, "maxItems": 36}
_FLOATS = {"type": "array", "items": _NUM}
_COV9 = {"type": "array", "items": _NUM, "minItems": 9, "maxItems": 9}
_TWIST = _obj({"linear": _XYZ, "angular": _XYZ})

JSON_SCHEMAS: dict[str, dict] = {
    "joint_state": _obj({
        "header": _HEADER, "name": {"type": "array", "items": {"type": "string"}},
        "position": _FLOATS, "velocity": _FLOATS, "effort": _FLOATS,
    }),
    "pose_stamped": _obj({"header": _HEADER, "pose": _POSE}),
    "odometry": _obj({
        "header": _HEADER, "child_frame_id": {"type": "string"},
        "pose": _obj({"pose": _POSE, "covariance": _COV}),
        "twist": _obj({"twist": _TWIST, "covariance": _COV}),
    }),
    "tf": _obj({"transforms": {"type": "array", "items": _obj({
        "header": _HEADER, "child_frame_id": {"type": "string"},
        "transform": _obj({"translation": _XYZ, "rotation": _QUAT}),
    })}}),
    "imu": _obj({
        "header": _HEADER, "orientation": _QUAT, "orientation_covariance": _COV9,
        "angular_velocity": _XYZ, "angular_velocity_covariance": _COV9,
        "linear_acceleration": _XYZ, "linear_acceleration_covariance": _COV9,
    }),
    "twist_stamped": _obj({"header": _HEADER, "twist": _TWIST}),
}


def json_schema_text(kind: str) -> str:
    """The JSON Schema text (jsonschema encoding) of a kind's JSON messages."""
    schema = {"$schema": "https://json-schema.org/draft/2020-12/schema",
              "title": ros2_schema_name(kind), **JSON_SCHEMAS[kind]}
    return json.dumps(schema, indent=1)
