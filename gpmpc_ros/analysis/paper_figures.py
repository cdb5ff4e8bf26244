"""Figures of the Table 1 study, after the paper's Figs. 4-7 (PNG, matplotlib's Agg backend)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .paper_study import SNAPSHOT_STEPS, Run  # noqa: E402

#: The figures `write_all` writes, in its order.
FIGURES = ('fig4_trajectories.png', 'fig5_horizons.png', 'fig6_7_errors_inputs.png')
COLOURS = {'gpmpc': 'tab:red', 'tmpc': 'tab:blue', 'qgpmpc': 'tab:green'}
LABELS = {'gpmpc': 'GPMPC', 'tmpc': 'T-MPC', 'qgpmpc': 'Q-GPMPC'}


def _box(ax, cfg) -> None:
    (x0, y0), (x1, y1) = cfg.box_min, cfg.box_max
    ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], 'k--', lw=1, label='visibility box')


def trajectories(runs: dict[str, Run], path: Path) -> None:
    """Fig. 4: image-plane trajectories with the box (a) and the camera's path in the world (b)."""
    fig, (ax_img, ax_world) = plt.subplots(1, 2, figsize=(12, 5))
    cfg = next(iter(runs.values())).config
    _box(ax_img, cfg)
    for kind, run in runs.items():
        o = run.observations
        ax_img.plot(o[:, 0], o[:, 1], color=COLOURS[kind], label=LABELS[kind])
        ax_img.plot(o[-1, 0], o[-1, 1], 'o', color=COLOURS[kind])
        ax_world.plot(run.poses[:, 0], run.poses[:, 1], color=COLOURS[kind], label=LABELS[kind])
        ax_world.plot(run.poses[-1, 0], run.poses[-1, 1], 'o', color=COLOURS[kind])
    ax_img.plot(*cfg.o_star[:2], 'k+', ms=14, mew=2, label='target')
    ax_img.plot(*run.observations[0, :2], 'b+', ms=14, mew=2, label='start')
    ax_img.set(xlabel='x_i (left)', ylabel='y_i (up)', title='(a) feature in the image plane')
    ax_img.invert_xaxis()   # x_i points left: draw it as the camera sees it
    ax_world.set(xlabel='X [m]', ylabel='Y [m]', title='(b) camera path in the world', aspect='equal')
    for ax in (ax_img, ax_world):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def horizons(runs: dict[str, Run], path: Path, *, kinds=('tmpc', 'gpmpc')) -> None:
    """Fig. 5: predicted horizons (mean, 95 % band) against the real horizon at a few steps.

    A run too short for any snapshot gets a figure that says so, so that the set of files is always complete.
    """
    kinds = [k for k in kinds if k in runs and runs[k].horizons]
    if not kinds:
        steps = max(run.inputs.shape[0] for run in runs.values())
        fig, ax = plt.subplots(figsize=(8, 2))
        ax.text(0.5, 0.5, f'no predicted horizon to show: the runs have {steps} steps, and the horizons are '
                f'taken at steps {", ".join(map(str, SNAPSHOT_STEPS))}', ha='center', va='center', wrap=True)
        ax.set_axis_off()
        fig.savefig(path, dpi=100)
        plt.close(fig)
        return
    n_snap = max(len(runs[k].horizons) for k in kinds)
    fig, axes = plt.subplots(2 * len(kinds), n_snap, figsize=(4 * n_snap, 3.2 * 2 * len(kinds)), squeeze=False)
    for r, kind in enumerate(kinds):
        run = runs[kind]
        for c, snap in enumerate(run.horizons):
            for j, name in enumerate(('x_i', 'y_i')):
                ax = axes[2 * r + j, c]
                t = snap.step + np.arange(snap.mean.shape[0])
                lo, hi = run.config.box_min[j], run.config.box_max[j]
                ax.fill_between(t, snap.mean[:, j] - 1.96 * snap.std[:, j], snap.mean[:, j] + 1.96 * snap.std[:, j],
                                color=COLOURS[kind], alpha=0.25, label='95 % band')
                ax.plot(t, snap.mean[:, j], '--', color=COLOURS[kind], label='predicted')
                ax.plot(t, snap.real[:, j], 'k:', label='real horizon')
                ax.axhline(lo, color='grey', lw=0.8)
                ax.axhline(hi, color='grey', lw=0.8)
                ax.set(title=f'{LABELS[kind]} step {snap.step}: {name}', xlabel='step')
                if r == 0 and c == 0 and j == 0:
                    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def errors_and_inputs(runs: dict[str, Run], path: Path, *, kinds=('gpmpc', 'qgpmpc')) -> None:
    """Figs. 6-7: errors in theta, x_i, y_i and commanded vs actual inputs over time."""
    kinds = [k for k in kinds if k in runs]
    fig, axes = plt.subplots(3, 2, figsize=(12, 9), sharex=True)
    for kind in kinds:
        run = runs[kind]
        t = np.arange(run.observations.shape[0])
        err = run.observations[:, :3] - np.asarray(run.config.o_star[:3])
        for i, name in enumerate(('x_i', 'y_i', 'theta [rad]')):
            axes[i, 0].plot(t, err[:, i], color=COLOURS[kind], label=LABELS[kind])
            axes[i, 0].set_ylabel(f'error {name}')
        for j, name in enumerate(('v [m/s]', 'w [rad/s]')):
            axes[j, 1].step(t[:-1], run.inputs[:, j], where='post', color=COLOURS[kind],
                            label=f'{LABELS[kind]} commanded')
            axes[j, 1].plot(t[1:], run.observations[1:, 3 + j], ':', color=COLOURS[kind],
                            label=f'{LABELS[kind]} actual')
            axes[j, 1].set_ylabel(name)
        axes[2, 1].semilogy(t, np.linalg.norm(err, axis=1) + 1e-9, color=COLOURS[kind], label=LABELS[kind])
    axes[2, 1].set_ylabel('|error| (log)')
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel('step')
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_all(runs: dict[str, Run], out: Path) -> list[Path]:
    """Write every figure into `out`; returns the paths."""
    paths = [out / name for name in FIGURES]
    trajectories(runs, paths[0])
    horizons(runs, paths[1])
    errors_and_inputs(runs, paths[2])
    return paths
