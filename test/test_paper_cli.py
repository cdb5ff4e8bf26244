"""`gpmpc paper`: bad options are one line naming the option, before any work and with no output; a run
too short for Fig. 5's horizons still writes every file, results.json last and strict."""
import json
from pathlib import Path

import pytest

from gpmpc_ros.cli import main


@pytest.mark.parametrize('args, error', [
    (['--steps', '1'], '--steps: must be >= 2, got 1'),
    (['--steps', '-5'], '--steps: must be >= 2, got -5'),
    (['--seeds', '0'], '--seeds: must be >= 1, got 0'),
    (['--set', 'foo=bar'], "--set: unknown controller parameter(s) ['foo']; known: ["),
    (['--set', 'kind=tmpc'], '--set kind: not settable'),
    (['--set', 'horizon=0'], '--set: horizon: must be an integer >= 1, got 0'),
    (['--set', 'T=abc'], "--set: T: must be a real number (not a bool or a string), got 'abc'"),
])
def test_bad_options_are_one_line_before_the_study(tmp_path: Path, capsys, args: list[str], error: str) -> None:
    out = tmp_path / 'paper'
    code = main(['paper', '--out', str(out), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith(f'gpmpc paper: error: {error}'), err
    assert not out.exists()


def test_a_bad_option_leaves_an_earlier_study_as_it_was(tmp_path: Path, capsys) -> None:
    out = tmp_path / 'paper'
    _earlier_study(out)
    assert main(['paper', '--steps', '1', '--out', str(out)]) == 2
    assert sorted(p.name for p in out.iterdir()) == sorted([*EARLIER_STUDY, 'notes.txt'])


def test_an_unusable_output_directory_is_refused_before_the_study(tmp_path: Path, capsys) -> None:
    (tmp_path / 'afile').write_text('')
    code = main(['paper', '--out', str(tmp_path / 'afile' / 'sub')])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err == [f'gpmpc paper: error: {tmp_path}/afile/sub: {tmp_path}/afile exists and is not a directory']


EARLIER_STUDY = ('results.json', 'failed.json', 'fig4_trajectories.png', 'fig5_horizons.png',
                 'fig6_7_errors_inputs.png')


def _earlier_study(out: Path) -> None:
    """What an earlier study left in `out`, and a file of the user's that no study writes."""
    out.mkdir()
    for name in EARLIER_STUDY:
        (out / name).write_text('{}\n')
    (out / 'notes.txt').write_text('mine\n')


def test_ctrl_c_is_one_line_and_exit_130_and_leaves_no_earlier_study(tmp_path: Path, capsys, monkeypatch) -> None:
    def interrupted(**_):
        raise KeyboardInterrupt
    monkeypatch.setattr('gpmpc_ros.commands.paper.run_study', interrupted)
    out = tmp_path / 'paper'
    _earlier_study(out)
    code = main(['paper', '--out', str(out)])
    assert code == 130
    assert capsys.readouterr().err.strip().splitlines() == ['gpmpc paper: interrupted']
    assert sorted(p.name for p in out.iterdir()) == ['notes.txt']


@pytest.mark.parametrize('steps, snapshots', [(10, []), (25, [20])])
def test_a_short_run_writes_every_file_with_the_snapshots_inside_it(tmp_path: Path, capsys, steps: int,
                                                                     snapshots: list[int]) -> None:
    """Also: its static errors are over the whole run, which results.json and the table say."""
    from gpmpc_ros.analysis.paper_study import run_study

    _, runs = run_study(steps=steps, progress=False)
    assert {kind: [h.step for h in rs[0].horizons] for kind, rs in runs.items()} == \
        {kind: snapshots for kind in runs}
    out = tmp_path / 'paper'
    assert main(['paper', '--steps', str(steps), '--out', str(out)]) == 0
    names = ('results.json', 'fig4_trajectories.png', 'fig5_horizons.png', 'fig6_7_errors_inputs.png')
    assert sorted(p.name for p in out.iterdir()) == sorted(names)
    results = json.loads((out / 'results.json').read_text(),
                         parse_constant=lambda name: pytest.fail(f'non-standard literal {name}'))
    assert results['scenario']['steps'] == steps
    assert results['scenario']['static_window_s'] == pytest.approx((steps + 1) * 0.05)
    assert {kind: [r['seed'] for r in entry['per_seed']] for kind, entry in results['controllers'].items()} == \
        {'gpmpc': [0], 'tmpc': [0], 'qgpmpc': [0]}
    printed = capsys.readouterr().out
    assert f'wrote {out / "results.json"}' in printed
    assert (f'note: e_theta, e_x, e_y are the mean |error| over all {steps + 1} samples of the run, o_0 included '
            f'(static_window_s = {(steps + 1) * 0.05:g}, a sample per T = 0.05 s), not over the final 2 s '
            '(40 samples)') in printed.splitlines()


def test_figures_that_fail_leave_no_results_json(tmp_path: Path, monkeypatch, capsys) -> None:
    """results.json marks a complete output: written after the figures, and an earlier run's removed first."""
    from gpmpc_ros.analysis import paper_figures

    def fail(runs, out):
        raise ValueError('figure failed')

    out = tmp_path / 'paper'
    out.mkdir()
    (out / 'results.json').write_text('{}\n')  # an earlier run's
    monkeypatch.setattr(paper_figures, 'write_all', fail)
    assert main(['paper', '--steps', '2', '--out', str(out)]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == 'gpmpc paper: error: figure failed'
    assert not (out / 'results.json').exists()


def test_ctrl_c_among_the_figures_leaves_none_of_them(tmp_path: Path, monkeypatch, capsys) -> None:
    """Before, the figures written before the Ctrl-C stayed (fig4 alone, or fig4 and fig5)."""
    from gpmpc_ros.analysis import paper_figures

    def interrupted(runs):
        raise KeyboardInterrupt

    monkeypatch.setattr(paper_figures, 'errors_and_inputs', interrupted)   # the last of the three
    out = tmp_path / 'paper'
    assert main(['paper', '--steps', '2', '--out', str(out)]) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == 'gpmpc paper: interrupted'
    assert list(out.iterdir()) == []


@pytest.mark.parametrize('args, error', [
    (['--set', 'T=0.1'], "controller T = 0.1 s differs from the plant's T = 0.05 s: give both one T"),
    (['--plant', '{tmp}/plant.yaml'], "controller T = 0.05 s differs from the plant's T = 0.1 s: give both one T"),
], ids=['--set T', '--plant T'])
def test_a_controller_T_other_than_the_plants_is_refused_before_the_study(tmp_path: Path, capsys, args: list[str],
                                                                          error: str) -> None:
    """Before, `--set T=0.1` ran the controller's model at 0.1 s on a plant stepping at 0.05 s."""
    (tmp_path / 'plant.yaml').write_text('T: 0.1\n')
    out = tmp_path / 'paper'
    code = main(['paper', '--out', str(out), *(a.format(tmp=tmp_path) for a in args)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith(f'gpmpc paper: error: {error}'), err
    assert not out.exists()


def test_a_failed_step_is_one_line_naming_it_and_exit_1(tmp_path: Path, capsys, monkeypatch) -> None:
    """Before, a numpy LinAlgError inside the study was `error: Array must not contain infs or NaNs.`, exit 2."""
    import numpy as np

    from gpmpc_ros.core.controller import Controller

    def fails(self, o, *args, **kwargs):
        raise np.linalg.LinAlgError('Array must not contain infs or NaNs')

    monkeypatch.setattr(Controller, 'step', fails)
    out = tmp_path / 'paper'
    # Before, an earlier study's results.json and figures stayed beside the failure, a complete-looking output.
    _earlier_study(out)
    code = main(['paper', '--steps', '2', '--out', str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert err[-1] == ('gpmpc paper: error: gpmpc, seed 0: step 0 failed at o = [0.5, 0.1, 0.0, 0.0, 0.0]: '
                       f'LinAlgError: Array must not contain infs or NaNs (the runs that had ended: {out / "failed.json"})'), err
    assert sorted(p.name for p in out.iterdir()) == ['failed.json', 'notes.txt']
    assert json.loads((out / 'failed.json').read_text())['scenario']['steps'] == 2


def test_a_failed_run_keeps_the_runs_that_had_ended(tmp_path: Path, capsys, monkeypatch) -> None:
    """Before, a failure in the last controller's last run lost every run of the study."""
    import json

    from gpmpc_ros.core.controller import Controller

    real_step = Controller.step
    qgpmpc_controllers = []

    def second_qgpmpc_fails(self, o, *args, **kwargs):
        if self.config.kind == 'qgpmpc' and self not in qgpmpc_controllers:
            qgpmpc_controllers.append(self)
        if qgpmpc_controllers[1:] == [self]:
            raise ValueError('solve: numerical failure')
        return real_step(self, o, *args, **kwargs)

    monkeypatch.setattr(Controller, 'step', second_qgpmpc_fails)
    out = tmp_path / 'paper'
    assert main(['paper', '--steps', '3', '--seeds', '2', '--out', str(out)]) == 1
    failed = json.loads((out / 'failed.json').read_text())
    assert failed['failed'] == {'kind': 'qgpmpc', 'seed': 1, 'error': 'qgpmpc, seed 1: step 0 failed at o = '
                                '[0.5, 0.1, 0.0, 0.0, 0.0]: ValueError: solve: numerical failure'}
    assert {kind: [r['seed'] for r in runs] for kind, runs in failed['finished_runs'].items()} == {
        'gpmpc': [0, 1], 'tmpc': [0, 1], 'qgpmpc': [0]}
    assert set(failed['finished_runs']['gpmpc'][0]) >= {'static_error', 'visibility_violations', 'settle_step'}
    assert failed['scenario']['run_seeds'] == [0, 1] and not (out / 'results.json').exists()
    monkeypatch.undo()
    assert main(['paper', '--steps', '3', '--out', str(out)]) == 0
    assert (out / 'results.json').exists() and not (out / 'failed.json').exists()
