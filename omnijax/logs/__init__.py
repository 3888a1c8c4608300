"""MCAP logs <-> arrays: read wheel joint states, a pose track, an IMU and a twist; write them (ROS 2 or JSON).

>>> from omnijax.logs import read_log, write_log, Log, JointStates, PoseTrack, ImuTrack, TwistTrack, LogMapping

See :func:`read_log`, :func:`write_log`, :func:`write_bag` and, for the JSON fields and
the ROS 2 schemas, :mod:`omnijax.logs.msgdefs`. Nothing here knows of robots.
"""

from omnijax.logs.reader import LogMapping, read_log
from omnijax.logs.types import ImuTrack, JointStates, Log, PoseTrack, TwistTrack
from omnijax.logs.writer import write_bag, write_log

__all__ = ["Log", "JointStates", "PoseTrack", "ImuTrack", "TwistTrack", "LogMapping", "read_log", "write_log",
           "write_bag"]
