"""Figures of the Table 1 study, after the paper's Figs. 4-7 (PNG, matplotlib's Agg backend).

Figs. 4 and 6-7 draw every run of the study, the first seed's bold and the others thin, so that they
show what the table aggregates; Fig. 5 shows the horizons of the first seed's run alone, and says so.
Image coordinates are normalised (x/z, y/z: no unit), times are plant time (a step is the plant's T).
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from gpmpc_ros.analysis.run_summary import MARKER_LABELS, MARKERS, mark  # noqa: E402

from .paper_study import SNAPSHOT_STEPS, Run, box_violation  # noqa: E402

#: The figures `write_all` writes, in its order.
FIGURES = ('fig4_trajectories.png', 'fig5_horizons.png', 'fig6_7_errors_inputs.png')
COLOURS = {'gpmpc': 'tab:red', 'tmpc': 'tab:blue', 'qgpmpc': 'tab:green'}
LABELS = {'gpmpc': 'GPMPC', 'tmpc': 'T-MPC', 'qgpmpc': 'Q-GPMPC'}
#: The first seed's run, and every other.
BOLD, THIN = {'lw': 1.8}, {'lw': 0.7, 'alpha': 0.5}
BOUND = {'color': '0.35', 'ls': '-.', 'lw': 1.0}   # box limits and input bounds


def _seeds(runs: dict[str, list[Run]]) -> list[int]:
    return [run.seed for run in next(iter(runs.values()))]


def _which_runs(runs: dict[str, list[Run]]) -> str:
    """What a figure drawing every run shows, for its title."""
    seeds = _seeds(runs)
    if len(seeds) == 1:
        return f'seed {seeds[0]} (one run per controller)'
    return f'{len(seeds)} runs per controller, seeds {seeds[0]}-{seeds[-1]}: seed {seeds[0]} bold, the others thin'


def _marker_legend(ax: Axes, whats: tuple[str, ...]) -> None:
    """The axes' legend, with a black entry per marker of `whats` after the labelled lines."""
    handles, labels = ax.get_legend_handles_labels()
    for what in whats:
        handles.append(Line2D([], [], ls='none', **{'color': 'k', **MARKERS[what]}))
        labels.append(MARKER_LABELS[what])
    ax.legend(handles, labels, fontsize=7)


def trajectories(runs: dict[str, list[Run]]) -> Figure:
    """Fig. 4: image-plane trajectories with the box (a) and the camera's path in the world (b).

    Each path has its start and end marked, concentric across controllers (the first the largest)
    so that ends which coincide stay visible; samples outside the box are crosses.
    """
    fig, (ax_img, ax_world) = plt.subplots(1, 2, figsize=(13, 5.5))
    cfg = next(iter(runs.values()))[0].config
    (x0, y0), (x1, y1) = cfg.box_min, cfg.box_max
    ax_img.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], 'k--', lw=1, label='visibility box')
    for n, (kind, kind_runs) in enumerate(runs.items()):
        size = 1.0 + 0.5 * (len(runs) - 1 - n)
        for i, run in enumerate(kind_runs):
            style = {'color': COLOURS[kind], 'label': LABELS[kind] if i == 0 else None, **(BOLD if i == 0 else THIN)}
            o = run.observations
            ax_img.plot(o[:, 0], o[:, 1], **style)
            ax_world.plot(run.poses[:, 0], run.poses[:, 1], **style)
            outside = box_violation(o[:, :2], cfg.box_min, cfg.box_max) > 0.0
            if outside.any():
                mark(ax_img, 'outside', o[outside, :2], color=COLOURS[kind])
            for ax, xy in ((ax_img, o[:, :2]), (ax_world, run.poses[:, :2])):
                mark(ax, 'start', xy[0], color=COLOURS[kind], size=size)
                mark(ax, 'end', xy[-1], color=COLOURS[kind], size=size)
    mark(ax_img, 'target', cfg.o_star[:2])
    ax_img.set(xlabel='x_i [-] (left)', ylabel='y_i [-] (up)', title='(a) feature in the image plane (normalised)')
    ax_img.invert_xaxis()   # x_i points left: draw it as the camera sees it
    ax_world.set(xlabel='X [m]', ylabel='Y [m]', title='(b) camera path in the world', aspect='equal')
    _marker_legend(ax_img, ('start', 'end', 'target', 'outside'))
    _marker_legend(ax_world, ('start', 'end'))
    for ax in (ax_img, ax_world):
        ax.grid(alpha=0.3)
    fig.suptitle(f'Fig. 4: {_which_runs(runs)}')
    fig.tight_layout()
    return fig


def horizons(runs: dict[str, list[Run]], *, kinds: tuple[str, ...] = ('tmpc', 'gpmpc')) -> Figure:
    """Fig. 5: predicted horizons (mean, 95 % band) against the real horizon at a few steps, of the first
    seed's run.

    A run too short for any snapshot gets a figure that says so, so that the set of files is always complete.
    """
    first = {kind: kind_runs[0] for kind, kind_runs in runs.items()}
    kinds = [k for k in kinds if k in first and first[k].horizons]
    if not kinds:
        steps = max(run.inputs.shape[0] for run in first.values())
        fig, ax = plt.subplots(figsize=(8, 2))
        ax.text(0.5, 0.5, f'no predicted horizon to show: the runs have {steps} steps, and the horizons are '
                f'taken at steps {", ".join(map(str, SNAPSHOT_STEPS))}', ha='center', va='center', wrap=True)
        ax.set_axis_off()
        return fig
    seeds = _seeds(runs)
    n_snap = max(len(first[k].horizons) for k in kinds)
    fig, axes = plt.subplots(2 * len(kinds), n_snap, figsize=(4 * n_snap, 3.2 * 2 * len(kinds) + 0.4), squeeze=False)
    for r, kind in enumerate(kinds):
        run = first[kind]
        for c, snap in enumerate(run.horizons):
            for j, name in enumerate(('x_i', 'y_i')):
                ax = axes[2 * r + j, c]
                t = (snap.step + np.arange(snap.mean.shape[0])) * run.T
                ax.fill_between(t, snap.mean[:, j] - 1.96 * snap.std[:, j], snap.mean[:, j] + 1.96 * snap.std[:, j],
                                color=COLOURS[kind], alpha=0.25, label='95 % band')
                ax.plot(t, snap.mean[:, j], '--', color=COLOURS[kind], label='predicted')
                ax.plot(t, snap.real[:, j], 'k:', label='real horizon')
                ax.axhline(run.config.box_min[j], **BOUND, label='box limit')
                ax.axhline(run.config.box_max[j], **BOUND)
                ax.set(title=f'{LABELS[kind]} step {snap.step} (t = {snap.step * run.T:.2f} s): {name}',
                       xlabel='t [s]', ylabel=f'{name} [-]')
                if r == 0 and c == 0 and j == 0:
                    ax.legend(fontsize=7)
    of_n = f', the first of {len(seeds)} runs per controller' if len(seeds) > 1 else ''
    fig.suptitle(f'Fig. 5: the horizons of one run, seed {seeds[0]}{of_n} (M = {first[kinds[0]].config.horizon} '
                 f'steps of T = {first[kinds[0]].T:g} s)')
    fig.tight_layout()
    return fig


def errors_and_inputs(runs: dict[str, list[Run]], *, kinds: tuple[str, ...] = ('gpmpc', 'qgpmpc')) -> Figure:
    """Figs. 6-7: errors in x_i, y_i, theta, commanded (and, of the first seed, actual) inputs with their
    bounds, and the errors on a log scale: the image-plane error's norm and |e_theta| apart, as their
    units differ."""
    kinds = [k for k in kinds if k in runs]
    fig, axes = plt.subplots(3, 2, figsize=(13, 10), sharex=True)
    for kind in kinds:
        colour, label = COLOURS[kind], LABELS[kind]
        for i, run in enumerate(runs[kind]):
            first = i == 0
            weight = BOLD if first else THIN
            t = np.arange(run.observations.shape[0]) * run.T
            err = run.observations[:, :3] - np.asarray(run.config.o_star[:3])
            for j in range(3):
                axes[j, 0].plot(t, err[:, j], color=colour, label=label if first else None, **weight)
            for j in range(2):
                axes[j, 1].step(t[:-1], run.inputs[:, j], where='post', color=colour,
                                label=f'{label} commanded' if first else None, **weight)
                if first:   # one run's: the others' would hide the commands
                    axes[j, 1].plot(t[1:], run.observations[1:, 3 + j], ':', color=colour, lw=1.2,
                                    label=f'{label} actual (seed {run.seed})')
            axes[2, 1].semilogy(t, np.hypot(err[:, 0], err[:, 1]) + 1e-9, '-', color=colour,
                                label=f'{label} |(e_x, e_y)| [-]' if first else None, **weight)
            axes[2, 1].semilogy(t, np.abs(err[:, 2]) + 1e-9, '--', color=colour,
                                label=f'{label} |e_θ| [rad]' if first else None, **weight)
    run = runs[kinds[0]][0]
    for j in range(2):
        axes[j, 1].axhline(run.config.u_min[j], **BOUND, label='input bound')
        axes[j, 1].axhline(run.config.u_max[j], **BOUND)
    for ax, name in zip(axes.flat, ('e_x [-]', 'v [m/s]', 'e_y [-]', 'w [rad/s]', 'e_θ [rad]',
                                    '|error| (log): image [-], θ [rad]')):
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel(f't [s] (plant time; a step is T = {run.T:g} s)')
    fig.suptitle(f'Figs. 6-7: errors and inputs, {_which_runs({k: runs[k] for k in kinds})}')
    fig.tight_layout()
    return fig


def write_all(runs: dict[str, list[Run]], out: Path) -> list[Path]:
    """Write every figure of the runs (per controller, in seed order) into `out`; returns the paths."""
    paths = [out / name for name in FIGURES]
    for make, path in zip((trajectories, horizons, errors_and_inputs), paths):
        fig = make(runs)
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return paths
