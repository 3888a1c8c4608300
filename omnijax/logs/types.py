"""The arrays a log turns into: wheel joint states, a tracked pose, an IMU and a body twist, each on its own clock.

These containers are the contract between the log readers, the writer, the simulator and
identification. They hold numpy float64 arrays in SI units; nothing here knows of robots.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class JointStates:
    """Wheel joint states, columns in the order of ``names``.

    Attributes:
        time: (T,) s, strictly increasing (header stamps, or log times where configured).
        position: (T, N) rad, wheel angles (unwrapped as logged).
        velocity: (T, N) rad/s, wheel speeds.
        effort: (T, N) N·m, wheel torques (NaN where the log carries no effort).
        names: the N joint names.
        topic: the channel they came from ("" when made in memory).
    """

    time: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray
    names: tuple[str, ...]
    topic: str = ""


@dataclasses.dataclass(frozen=True)
class PoseTrack:
    """A tracked planar pose of the robot's body frame in the world frame.

    Attributes:
        time: (T,) s, strictly increasing.
        pose: (T, 3) [x m, y m, φ rad], φ unwrapped over time (continuous, not wrapped to ±π).
        topic: the channel it came from ("" when made in memory).
        frame_id: the world frame's name; child_frame_id: the body frame's name.
    """

    time: np.ndarray
    pose: np.ndarray
    topic: str = ""
    frame_id: str = "world"
    child_frame_id: str = "base_link"


@dataclasses.dataclass(frozen=True)
class ImuTrack:
    """An IMU's samples (``sensor_msgs/msg/Imu``), in the IMU's own frame.

    ROS marks a quantity the IMU does not measure with element 0 of its covariance set to
    -1; such samples are NaN here (and ``orientation`` is None when no message has one).

    Attributes:
        time: (T,) s, strictly increasing.
        angular_velocity: (T, 3) rad/s about the IMU's x, y, z axes (z: the yaw rate of a
            level IMU).
        linear_acceleration: (T, 3) m/s², the specific force along x, y, z (a level IMU at
            rest reads about +9.81 on z).
        orientation: (T, 4) unit quaternions [x, y, z, w] of the IMU frame in the IMU's world
            frame, or None (not measured).
        topic: the channel it came from ("" when made in memory).
        frame_id: the IMU's frame (the messages' header frame_id).
    """

    time: np.ndarray
    angular_velocity: np.ndarray
    linear_acceleration: np.ndarray
    orientation: np.ndarray | None = None
    topic: str = ""
    frame_id: str = "imu_link"

    @property
    def yaw(self) -> np.ndarray | None:
        """(T,) rad, the orientation's yaw, unwrapped over the samples that have one (NaN
        where a sample has none); None without an orientation."""
        if self.orientation is None:
            return None
        q = np.asarray(self.orientation, np.float64)
        x, y, z, w = q.T
        yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        known = np.isfinite(yaw)
        yaw[known] = np.unwrap(yaw[known])
        return yaw


@dataclasses.dataclass(frozen=True)
class TwistTrack:
    """A body twist stream: the velocity of the body frame, in the body frame.

    From a ``nav_msgs/msg/Odometry`` twist (expressed in its child frame) or a
    ``geometry_msgs/msg/TwistStamped`` (expressed in its header frame).

    Attributes:
        time: (T,) s, strictly increasing.
        twist: (T, 3) [v_x m/s, v_y m/s, ω rad/s] along the frame's x, y axes and about z.
        topic: the channel it came from ("" when made in memory).
        frame_id: the frame the twist is expressed in (the body frame).
    """

    time: np.ndarray
    twist: np.ndarray
    topic: str = ""
    frame_id: str = "base_link"


@dataclasses.dataclass(frozen=True)
class Log:
    """One robot log: its wheel joint states and its pose track, plus what reading it noticed.

    Attributes:
        joints: the wheel joint states (None if the log has none).
        pose: the pose track (None if the log has none).
        source: the path it was read from ("" when made in memory).
        notes: one-line messages about choices the reader made or data it had to drop
            (which channel it picked, chunks lost to corruption, ...), for the user to see.
        time_origin_ns: the stamp, in integer ns, that ``time`` 0 stands for: times are
            ``(stamp_ns - time_origin_ns) / 1e9`` s, so wall-clock stamps (~1.7e18 ns) keep
            ns resolution in float64. 0 for logs whose stamps start under 1e6 s.
        imu: the IMU samples (None if the log has none, or none was chosen).
        twist: a body twist stream (None if the log has none, or none was chosen).
        extras: further tracks (:class:`PoseTrack`, :class:`TwistTrack`, :class:`ImuTrack`),
            each on its own ``topic``: what a simulated log holds besides the streams above
            (wheel odometry, a fused pose). The writer writes each as its own channel; a
            PoseTrack and a TwistTrack on one topic become one ``nav_msgs/msg/Odometry``.
            The reader leaves it empty.
    """

    joints: JointStates | None
    pose: PoseTrack | None
    source: str = ""
    notes: tuple[str, ...] = ()
    time_origin_ns: int = 0
    imu: ImuTrack | None = None
    twist: TwistTrack | None = None
    extras: tuple = ()

    def extra(self, topic: str, kind: type):
        """The track of class ``kind`` (PoseTrack, TwistTrack, ImuTrack) on ``topic`` in ``extras``.

        Raises:
            KeyError: there is none (the message lists the extras there are).
        """
        for track in self.extras:
            if track.topic == topic and isinstance(track, kind):
                return track
        have = ", ".join(f"{t.topic} ({type(t).__name__})" for t in self.extras) or "none"
        raise KeyError(f"no {kind.__name__} on {topic} among the log's extras ({have})")
