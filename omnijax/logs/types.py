"""The arrays a log turns into: wheel joint states and a tracked pose, each on its own clock.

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
    """

    joints: JointStates | None
    pose: PoseTrack | None
    source: str = ""
    notes: tuple[str, ...] = ()
    time_origin_ns: int = 0
