"""A servo run's summary (converged?, errors, box violations, latencies) and figures; one marker per meaning
in every figure of the package."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gpmpc_ros.analysis.stats import percentiles
from gpmpc_ros.io.runs import Run

if TYPE_CHECKING:
    from matplotlib.axes import Axes

#: One meaning per marker in every figure of the package (the loop's, replay's and the paper's): start
#: and end in their path's colour, the target black; sizes are matplotlib points, scaled by `mark`.
MARKERS: dict[str, dict[str, Any]] = {
    'start': {'marker': 's', 'mfc': 'none', 'ms': 9.0, 'mew': 1.5},
    'end': {'marker': 'o', 'mfc': 'none', 'ms': 9.0, 'mew': 1.5},
    'target': {'marker': '*', 'ms': 15.0, 'color': 'k', 'zorder': 1.5},   # under the paths, which end on it
    'outside': {'marker': 'x', 'ms': 6.0, 'mew': 1.2},
}
MARKER_LABELS = {'start': 'start', 'end': 'end', 'target': 'target o*', 'outside': 'sample outside the box'}


def summarise(run: Run, *, target: np.ndarray, tolerance: np.ndarray, box_min: np.ndarray,
              box_max: np.ndarray, latency: bool) -> dict[str, Any]:
    """Converged?, final errors, box violations, time to tolerance, and (if `latency`) image→Twist delays.

    `samples` counts the distinct frames (`load_run`); before the first heading θ is NaN and no sample
    is within tolerance.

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
        'samples': int(s.shape[0]),   # distinct frames: features of distinct stamps (`load_run`)
        'duration_s': float(run.feature_t[-1] - run.feature_t[0]),
        'commands': int(run.command.shape[0]),
        'image_to_twist_ms': percentiles(run.command_delay_ms) if latency else None,
    }


def mark(ax: Axes, what: str, xy: np.ndarray, *, color: str = 'k', size: float = 1.0, label: bool = False) -> None:
    """Draw the MARKERS[`what`] marker at `xy`, (2,) or (n, 2); `size` scales it (concentric markers keep
    coinciding ones visible); `label`: with its MARKER_LABELS entry, for the legend."""
    style = {'color': color, **MARKERS[what]}
    style['ms'] *= size
    xy = np.atleast_2d(xy)
    ax.plot(xy[:, 0], xy[:, 1], ls='none', label=MARKER_LABELS[what] if label else None, **style)


def plot_run(run: Run, out_dir: str | Path, *, target: np.ndarray, tolerance: np.ndarray,
             box_min: np.ndarray, box_max: np.ndarray, title: str) -> list[Path]:
    """Write trajectory.png (image plane, box, start, end, target), errors.png and commands.png to `out_dir`."""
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
    path = ax.plot(s[:, 0], s[:, 1], lw=1.2, label='feature')[0]
    if s.size:
        mark(ax, 'start', s[0, :2], color=path.get_color(), label=True)
        mark(ax, 'end', s[-1, :2], color=path.get_color(), label=True)
    mark(ax, 'target', target[:2], label=True)
    ax.invert_xaxis()  # x_i points left
    ax.set(xlabel='x_i [-] (left)', ylabel='y_i [-] (up)', title=f'{title}: image plane (normalised coordinates)')
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(paths[0], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(6, 6))
    for i, (ax, name) in enumerate(zip(axes, ('e_x [-] (normalised)', 'e_y [-] (normalised)', 'e_θ [rad]'))):
        ax.plot(run.feature_t - t0, s[:, i] - target[i], lw=1.0)
        ax.axhspan(-tolerance[i], tolerance[i], color='g', alpha=0.2)
        ax.set_ylabel(name)
    # θ is NaN before the first heading (`Run.state`): shade that span, which says why its line starts late
    first_heading = run.heading_t[0] if run.heading.size else (run.feature_t[-1] if run.feature_t.size else t0)
    if first_heading > t0:
        axes[2].axvspan(0.0, first_heading - t0, color='0.85')
        axes[2].text(0.0, 0.5, ' no heading yet', transform=axes[2].get_xaxis_transform(), va='center', fontsize=7)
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
