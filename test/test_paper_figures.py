"""`gpmpc paper`'s figures: every seed drawn (Figs. 4, 6-7) or the one shown named (Fig. 5), one meaning per
marker across the package's figures, and axes with units, plant time and the bounds drawn.

The figures are taken as `gpmpc paper` saves them (Figure.savefig recorded), so that the tests read what
the PNGs show."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

from gpmpc_ros.cli import main
from gpmpc_ros.core.controller import ControllerConfig
from gpmpc_ros.analysis.run_summary import plot_run
from gpmpc_ros.io.runs import Run as LoopRun
from figure_helpers import saved_figures

SEEDS, STEPS, T = 2, 25, 0.05
COLOURS = {'gpmpc': 'tab:red', 'tmpc': 'tab:blue', 'qgpmpc': 'tab:green'}


@pytest.fixture(scope='module')
def paper(tmp_path_factory) -> dict[str, Figure]:
    """The figures of `gpmpc paper --seeds 2 --steps 25` (Fig. 5 has the horizon at step 20)."""
    out = tmp_path_factory.mktemp('paper')
    with pytest.MonkeyPatch.context() as monkeypatch:
        return saved_figures(monkeypatch, lambda: main(['paper', '--seeds', str(SEEDS), '--steps', str(STEPS),
                                                         '--out', str(out)]))


def _paths(ax, colour: str) -> list:
    """The solid lines (paths, errors) of one colour."""
    return [line for line in ax.get_lines() if line.get_color() == colour and line.get_linestyle() == '-']


def _markers(ax, marker: str, colour: str) -> int:
    return sum(len(line.get_xdata()) for line in ax.get_lines()
               if line.get_marker() == marker and line.get_color() == colour and line.get_linestyle() == 'None')


@pytest.mark.parametrize('name, title, axes, kinds', [
    ('fig4_trajectories.png', 'Fig. 4: 2 runs per controller, seeds 0-1: seed 0 bold, the others thin', (0, 1),
     ('gpmpc', 'tmpc', 'qgpmpc')),
    ('fig6_7_errors_inputs.png', 'Figs. 6-7: errors and inputs, 2 runs per controller, seeds 0-1: seed 0 bold, '
     'the others thin', (0, 2, 4), ('gpmpc', 'qgpmpc')),
    ('fig5_horizons.png', 'Fig. 5: the horizons of one run, seed 0, the first of 2 runs per controller', (), ()),
])
def test_every_seed_is_drawn_or_the_one_shown_is_named(paper: dict[str, Figure], name: str, title: str,
                                                       axes: tuple[int, ...], kinds: tuple[str, ...]) -> None:
    """Before, `--seeds 2` drew seed 0 alone, unsaid: byte for byte the figures of `--seeds 1`."""
    fig = paper[name]
    assert fig._suptitle is not None and fig._suptitle.get_text().startswith(title)
    for i in axes:
        for kind in kinds:
            paths = _paths(fig.axes[i], COLOURS[kind])
            assert len(paths) == SEEDS, (name, i, kind)
            assert paths[0].get_linewidth() > paths[1].get_linewidth()   # seed 0 bold


def test_fig4_marks_each_path_start_and_end(paper: dict[str, Figure]) -> None:
    """Before, (b) had end dots only, GPMPC's hidden under Q-GPMPC's, and (a) one start for all."""
    for ax in paper['fig4_trajectories.png'].axes:
        for kind, colour in COLOURS.items():
            assert _markers(ax, 's', colour) == SEEDS and _markers(ax, 'o', colour) == SEEDS, (ax.get_title(), kind)
        sizes = {line.get_color(): line.get_markersize() for line in ax.get_lines() if line.get_marker() == 'o'}
        assert len(set(sizes.values())) == len(COLOURS)   # concentric: coinciding ends stay visible


@pytest.mark.parametrize('outside', [[], [2], [1, 3]])
def test_fig4_marks_the_samples_outside_the_box(outside: list[int]) -> None:
    """Before, a run outside the box by 0.0039 looked like one inside it."""
    from gpmpc_ros.analysis.paper_figures import trajectories
    from gpmpc_ros.analysis.paper_study import run_study

    _, runs = run_study(steps=4, progress=False)
    runs['tmpc'][0].observations[outside, 0] = 0.6   # x_i beyond box_max 0.58
    image = trajectories(runs).axes[0]
    assert {kind: _markers(image, 'x', colour) for kind, colour in COLOURS.items()} == \
        {'gpmpc': 0, 'tmpc': len(outside), 'qgpmpc': 0}


def _loop_figures(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> dict[str, Figure]:
    cfg = ControllerConfig.experiment()
    t = np.arange(10) * 0.1
    run = LoopRun(feature_t=t, feature=np.linspace([0.5, 0.05], cfg.o_star[:2], 10), heading_t=t,
                  heading=np.linspace(-0.5, 0.0, 10), command_t=t, command=np.zeros((10, 2)),
                  command_delay_ms=np.zeros(10))
    return saved_figures(monkeypatch, lambda: plot_run(
        run, tmp_path, target=np.asarray(cfg.o_star), tolerance=np.asarray(cfg.goal_tolerance),
        box_min=np.asarray(cfg.box_min), box_max=np.asarray(cfg.box_max), title='loop'))


def test_a_marker_means_one_thing_in_every_figure(paper: dict[str, Figure], monkeypatch, tmp_path) -> None:
    """Before, a black + was the paper's target and the loop's end, and a blue + the start (near T-MPC's blue)."""
    figures = {**paper, **_loop_figures(monkeypatch, tmp_path)}
    meanings: dict[str, set[str]] = {}
    for name, fig in figures.items():
        for ax in fig.axes:
            legend = ax.get_legend()
            if legend is None:
                continue
            for handle, text in zip(legend.legend_handles, legend.get_texts()):
                marker = getattr(handle, 'get_marker', lambda: 'None')()
                if marker not in ('None', '', None):
                    meanings.setdefault(marker, set()).add(text.get_text())
    assert meanings == {'s': {'start'}, 'o': {'end'}, '*': {'target o*'}, 'x': {'sample outside the box'}}


def test_fig5_axes_have_units_plant_time_and_the_box_limits(paper: dict[str, Figure]) -> None:
    """Before, the y-axes had no label, time was in steps with no T, and the grey box lines were unnamed."""
    fig = paper['fig5_horizons.png']
    cfg = ControllerConfig.table1()
    for ax in fig.axes:
        name = 'x_i' if ax.get_title().endswith('x_i') else 'y_i'
        j = ('x_i', 'y_i').index(name)
        assert ax.get_ylabel() == f'{name} [-]' and ax.get_xlabel() == 't [s]'
        assert 'step 20 (t = 1.00 s)' in ax.get_title()
        predicted = next(line for line in ax.get_lines() if line.get_linestyle() == '--')
        np.testing.assert_allclose(predicted.get_xdata(), (20 + np.arange(cfg.horizon + 1)) * T)
        limits = sorted(line.get_ydata()[0] for line in ax.get_lines() if line.get_linestyle() == '-.')
        assert limits == [cfg.box_min[j], cfg.box_max[j]]
    assert 'box limit' in [text.get_text() for text in fig.axes[0].get_legend().get_texts()]


def test_fig6_7_axes_have_units_plant_time_and_the_input_bounds(paper: dict[str, Figure]) -> None:
    """Before: time in steps, no input bounds, and a log panel of one norm mixing image coordinates and rad."""
    axes = paper['fig6_7_errors_inputs.png'].axes
    cfg = ControllerConfig.table1()
    assert [ax.get_ylabel() for ax in axes] == ['e_x [-]', 'v [m/s]', 'e_y [-]', 'w [rad/s]', 'e_θ [rad]',
                                                '|error| (log): image [-], θ [rad]']
    assert [ax.get_xlabel() for ax in axes[-2:]] == ['t [s] (plant time; a step is T = 0.05 s)'] * 2
    np.testing.assert_allclose(_paths(axes[0], COLOURS['gpmpc'])[0].get_xdata(), np.arange(STEPS + 1) * T)
    for j, ax in enumerate(axes[1:4:2]):
        bounds = sorted(line.get_ydata()[0] for line in ax.get_lines() if line.get_linestyle() == '-.')
        assert bounds == [cfg.u_min[j], cfg.u_max[j]]
        assert 'input bound' in [text.get_text() for text in ax.get_legend().get_texts()]
    assert [text.get_text() for text in axes[5].get_legend().get_texts()] == [
        'GPMPC |(e_x, e_y)| [-]', 'GPMPC |e_θ| [rad]', 'Q-GPMPC |(e_x, e_y)| [-]', 'Q-GPMPC |e_θ| [rad]']
