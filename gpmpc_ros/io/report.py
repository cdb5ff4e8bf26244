"""A servo run read back from its bag: image-plane trajectory, errors, commands, summary and figures."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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
        """(n, 3) x, y, θ at the feature stamps (heading interpolated)."""
        theta = np.interp(self.feature_t, self.heading_t, self.heading) if self.heading.size else \
            np.full(self.feature_t.shape, np.nan)
        return np.column_stack([self.feature, theta])


def load_run(bag: str | Path, *, prefix: str = '') -> Run:
    """Read feature, heading and stamped commands of a bag (topics under `prefix`, e.g. '/replay')."""
    series: dict[str, list] = {FEATURE: [], HEADING: [], COMMAND: []}
    names = {prefix + topic: topic for topic in series}
    for m in read_messages(bag, topics=names):
        topic = names[m.topic]
        t = stamp_to_ns(m.msg.header.stamp)
        if topic == FEATURE:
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


def percentiles_ms(values_ms: np.ndarray) -> dict[str, float | None]:
    """p50, p95, p99 and max of latencies [ms]; None for no samples."""
    if values_ms.size == 0:
        return {'p50': None, 'p95': None, 'p99': None, 'max': None, 'n': 0}
    p50, p95, p99 = np.percentile(values_ms, [50, 95, 99])
    return {'p50': float(p50), 'p95': float(p95), 'p99': float(p99), 'max': float(values_ms.max()),
            'n': int(values_ms.size)}


def summarise(run: Run, *, target: np.ndarray, tolerance: np.ndarray, box_min: np.ndarray,
              box_max: np.ndarray, latency: bool) -> dict[str, Any]:
    """Converged?, final errors, box violations, time to tolerance, and (if `latency`) image→Twist delays.

    Args:
        target: o* (x, y, θ used); tolerance: (3,) |e_x|, |e_y|, |e_θ|.
        box_min, box_max: (2,) visibility box of x_i, y_i.
        latency: whether bag receive times and image stamps share one clock (real-time runs).
    """
    s = run.state()
    if s.shape[0] == 0:
        return {'converged': False, 'samples': 0, 'reason': 'no feature was recorded'}
    error = s - np.asarray(target, dtype=float)[:3]
    inside = np.all(np.abs(error) < tolerance, axis=1)
    outside_box = np.any((s[:, :2] < box_min) | (s[:, :2] > box_max), axis=1)
    first = int(np.argmax(inside)) if inside.any() else None
    return {
        'converged': bool(inside[-1] and not outside_box.any()),
        'final_in_tolerance': bool(inside[-1]),
        'final_state': {'x': float(s[-1, 0]), 'y': float(s[-1, 1]), 'theta': float(s[-1, 2])},
        'final_error': {'x': float(error[-1, 0]), 'y': float(error[-1, 1]), 'theta': float(error[-1, 2])},
        'time_to_tolerance_s': None if first is None else float(run.feature_t[first] - run.feature_t[0]),
        'box_violations': int(outside_box.sum()),
        'samples': int(s.shape[0]),
        'duration_s': float(run.feature_t[-1] - run.feature_t[0]),
        'commands': int(run.command.shape[0]),
        'image_to_twist_ms': percentiles_ms(run.command_delay_ms) if latency else None,
    }


def plot_run(run: Run, out_dir: str | Path, *, target: np.ndarray, tolerance: np.ndarray,
             box_min: np.ndarray, box_max: np.ndarray, title: str) -> list[Path]:
    """Write trajectory.png (image plane, box, target), errors.png and commands.png to `out_dir`."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s = run.state()
    t0 = run.feature_t[0] if run.feature_t.size else 0.0
    paths = [out / 'trajectory.png', out / 'errors.png', out / 'commands.png']

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.add_patch(plt.Rectangle(box_min, *(np.asarray(box_max) - box_min), fill=False, ls='--', color='k',
                               label='visibility box'))
    ax.plot(s[:, 0], s[:, 1], lw=1.2, label='feature')
    if s.size:
        ax.plot(*s[0, :2], 'b+', ms=12, label='start')
        ax.plot(*s[-1, :2], 'k+', ms=12, label='end')
    ax.plot(target[0], target[1], 'r+', ms=12, label='target')
    ax.invert_xaxis()  # x_i points left
    ax.set(xlabel='x_i (left)', ylabel='y_i (up)', title=f'{title}: image plane')
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(paths[0], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(6, 6))
    for i, (ax, name) in enumerate(zip(axes, ('e_x', 'e_y', 'e_θ [rad]'))):
        ax.plot(run.feature_t - t0, s[:, i] - target[i], lw=1.0)
        ax.axhspan(-tolerance[i], tolerance[i], color='g', alpha=0.2)
        ax.set_ylabel(name)
    axes[-1].set_xlabel('t [s]')
    axes[0].set_title(f'{title}: errors (green: tolerance)')
    fig.tight_layout()
    fig.savefig(paths[1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(6, 4))
    for i, (ax, name) in enumerate(zip(axes, ('v_d [m/s]', 'w_d [rad/s]'))):
        ax.step(run.command_t - t0, run.command[:, i], where='post', lw=1.0)
        ax.set_ylabel(name)
    axes[-1].set_xlabel('t [s]')
    axes[0].set_title(f'{title}: commands')
    fig.tight_layout()
    fig.savefig(paths[2], dpi=120)
    plt.close(fig)
    return paths
