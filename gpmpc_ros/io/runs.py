"""A servo run read back from its bag: the image-plane trajectory, heading and commands it recorded."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gpmpc_ros.io.bags import read_messages
from gpmpc_ros.io.messages import NS_PER_S, stamp_to_ns

FEATURE, HEADING, COMMAND, CMD_VEL = '/gpmpc/feature', '/gpmpc/heading', '/gpmpc/command', '/cmd_vel'


@dataclass
class Run:
    """The time series of one run. Stamps are header stamps [s] unless noted."""

    feature_t: np.ndarray   # (n,)
    feature: np.ndarray     # (n, 2) x_i, y_i
    heading_t: np.ndarray   # (m,)
    heading: np.ndarray     # (m,) θ [rad]
    command_t: np.ndarray   # (k,) stamp of the image each command answers
    command: np.ndarray     # (k, 2) [v_d m/s, w_d rad/s]
    command_delay_ms: np.ndarray  # (k,) bag receive time − image stamp [ms]; a latency on one clock only

    def state(self) -> np.ndarray:
        """(n, 3) x, y, θ at the feature stamps: θ interpolated, held after the last heading, and NaN
        before the first (the gyro calibrating: no heading was measured, so none is drawn or judged)."""
        theta = np.interp(self.feature_t, self.heading_t, self.heading, left=np.nan) if self.heading.size else \
            np.full(self.feature_t.shape, np.nan)
        return np.column_stack([self.feature, theta])


def load_run(bag: str | Path, *, prefix: str = '') -> Run:
    """Read feature, heading and stamped commands of a bag (topics under `prefix`, e.g. '/replay').

    A feature with the stamp of the one before it (a lock-step resend of the same frame, which the
    controller skips) is left out: each frame counts once, as it was first perceived.
    """
    series: dict[str, list] = {FEATURE: [], HEADING: [], COMMAND: []}
    names = {prefix + topic: topic for topic in series}
    for m in read_messages(bag, topics=names):
        topic = names[m.topic]
        t = stamp_to_ns(m.msg.header.stamp)
        if topic == FEATURE:
            if not series[topic] or series[topic][-1][0] != t:
                series[topic].append((t, m.msg.point.x, m.msg.point.y))
        elif topic == HEADING:
            if math.isfinite(m.msg.vector.z):  # NaN: a gyro reporting its calibration (report_calibration)
                series[topic].append((t, m.msg.vector.z))
        else:
            series[topic].append((t, m.msg.twist.linear.x, m.msg.twist.angular.z, m.timestamp - t))

    def table(rows: list, width: int) -> np.ndarray:
        return np.array(rows, dtype=float).reshape(-1, width)

    f, h, c = table(series[FEATURE], 3), table(series[HEADING], 2), table(series[COMMAND], 4)
    return Run(feature_t=f[:, 0] / NS_PER_S, feature=f[:, 1:], heading_t=h[:, 0] / NS_PER_S, heading=h[:, 1],
               command_t=c[:, 0] / NS_PER_S, command=c[:, 1:3], command_delay_ms=c[:, 3] / 1e6)
