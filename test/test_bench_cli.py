"""`gpmpc bench`: bad options are one line naming the option, before any work and with no output;
the summary PNG; a failed section keeps the others' results."""
import sys
from pathlib import Path

import pytest

from gpmpc_ros.cli import main
from gpmpc_ros.commands.bench import _bars, _plot

TIMING = {'median': 4.3, 'p95': 7.2}


@pytest.mark.parametrize('states, starts', [(20, 0), (2, 3)])
def test_reference_starts_outside_their_range_are_refused(tmp_path: Path, capsys, states: int, starts: int) -> None:
    out = tmp_path / 'bench.json'
    code = main(['bench', '--only', 'reference', '--reference-states', str(states), '--reference-starts', str(starts),
                 '--out', str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err == [f'gpmpc bench: error: --reference-starts: need 1 <= starts <= --reference-states ({states}), '
                   f'got {starts}']
    assert not out.exists()


REFERENCE = {'ilqr_step_ms': TIMING, 'step_ms': TIMING, 'input_bounded': {'step_ms': TIMING},
             'cost_ratios': [1.4, 35.3, 1.0], 'cost_ratio': 12.6, 'cost_ratio_median': 1.4}
LOOP = {'at_recorder': {'p50': 20.0, 'p95': 25.0, 'p99': 29.0, 'max': 31.0, 'n': 400}}
NO_COMMAND = {'at_recorder': {'p50': None, 'p95': None, 'p99': None, 'max': None, 'n': 0}}


@pytest.mark.parametrize('result', [
    {'controller_step_ms': {'gpmpc': TIMING, 'tmpc': TIMING}},
    {'controller_step_ms': {'gpmpc': TIMING, 'tmpc': TIMING}, 'reference_solver': REFERENCE},
    {'image_to_twist_ms': LOOP},
    {'image_to_twist_ms': NO_COMMAND},  # nothing measured: the PNG says so
], ids=['controller', 'with reference', 'loop alone', 'loop without a command'])
def test_the_summary_png_is_written_for_any_sections(tmp_path: Path, result: dict) -> None:
    _plot(result, tmp_path / 'bench.png')
    assert (tmp_path / 'bench.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


@pytest.mark.parametrize('args, error', [
    (['--only', 'controller', '--steps', '0'], '--steps: must be >= 1, got 0'),
    (['--only', 'controller', '--steps', '-1'], '--steps: must be >= 1, got -1'),
    (['--reference-states', '0', '--reference-starts', '0'], '--reference-states: must be >= 1, got 0'),
    (['--only', 'loop', '--loop-seconds', '0'], '--loop-seconds: must be > 0, got 0.0'),
    (['--only', 'loop', '--loop-seconds', '-2'], '--loop-seconds: must be > 0, got -2.0'),
    (['--only', 'loop', '--loop-seconds', 'nan'], '--loop-seconds: must be a finite number > 0, got nan'),
])
def test_numeric_options_outside_their_range_are_refused(tmp_path: Path, capsys, args: list[str], error: str) -> None:
    out = tmp_path / 'bench.json'
    code = main(['bench', *args, '--out', str(out)])
    assert code == 2
    assert capsys.readouterr().err.strip().splitlines() == [f'gpmpc bench: error: {error}']
    assert not out.exists()


@pytest.mark.parametrize('out, error', [
    ('afile/b.json', '{tmp}/afile: {tmp}/afile exists and is not a directory'),
    ('adir', '{tmp}/adir: is a directory, expected a file name'),
    ('b.png', '--out: {tmp}/b.png: the PNG is written beside the JSON'),
])
def test_an_unusable_output_path_is_refused_before_any_work(tmp_path: Path, capsys, out: str, error: str) -> None:
    (tmp_path / 'afile').write_text('')
    (tmp_path / 'adir').mkdir()
    code = main(['bench', '--only', 'controller', '--out', str(tmp_path / out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith('gpmpc bench: error: ' + error.format(tmp=tmp_path)), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ['adir', 'afile']


def test_the_json_is_strict_and_the_png_written_for_the_loop_alone(tmp_path: Path, monkeypatch, capsys) -> None:
    """A loop figure that is NaN (a diagnostic never published) is null in the file and on stdout."""
    import json

    from gpmpc_ros.commands import loop

    measured = {'at_publish': {'p50': 19.0, 'p99': 28.0}, 'at_recorder': {'p50': 20.0, 'p95': 25.0, 'p99': 29.0,
                                                                          'max': 31.0, 'n': 400},
                'step_ms_max': float('nan')}
    monkeypatch.setattr(loop, 'measure_image_to_twist', lambda duration_s: measured)
    out = tmp_path / 'b.json'
    assert main(['bench', '--only', 'loop', '--loop-seconds', '1', '--out', str(out)]) == 0
    strict = {'parse_constant': lambda name: pytest.fail(f'non-standard literal {name}')}
    for text in (out.read_text(), capsys.readouterr().out):
        assert json.loads(text, **strict)['image_to_twist_ms']['step_ms_max'] is None
    assert (tmp_path / 'b.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


@pytest.mark.parametrize('failure', [RuntimeError('image_to_twist: node(s) died: perception_node'),
                                     KeyboardInterrupt()])
def test_a_failed_section_keeps_what_the_others_measured(tmp_path: Path, monkeypatch, capsys, failure) -> None:
    """Before, a loop whose node died raised after the other sections, and their results were lost."""
    import json

    from gpmpc_ros.commands import loop
    from gpmpc_ros.analysis import benchmarks

    def fails(duration_s):
        raise failure

    monkeypatch.setattr(benchmarks, 'benchmark_perception', lambda: {'median_ms': 4.0, 'p95_ms': 6.0})
    monkeypatch.setattr(loop, 'measure_image_to_twist', fails)
    out = tmp_path / 'b.json'
    code = main(['bench', '--only', 'loop', '--only', 'perception', '--out', str(out)])
    why = 'interrupted' if isinstance(failure, KeyboardInterrupt) else str(failure)
    assert code == (130 if why == 'interrupted' else 1)
    assert json.loads(out.read_text()) == {'perception_ms': {'median_ms': 4.0, 'p95_ms': 6.0},
                                           'failed_sections': {'loop': why}}
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert error == f'gpmpc bench: error: loop: {why} (what was measured is in {out})'
    assert (tmp_path / 'b.png').exists()


def test_the_reference_without_casadi_is_a_failed_section_naming_the_extra(tmp_path: Path, monkeypatch) -> None:
    import json

    monkeypatch.setitem(sys.modules, 'casadi', None)  # import casadi raises ModuleNotFoundError
    monkeypatch.delitem(sys.modules, 'gpmpc_ros.bench.reference', raising=False)
    out = tmp_path / 'b.json'
    assert main(['bench', '--only', 'reference', '--out', str(out)]) == 1
    assert json.loads(out.read_text())['failed_sections'] == {
        'reference': "the IPOPT reference needs CasADi, a bench extra: pip install -e '.[bench]'"}


def test_the_progress_says_tmpc_has_no_gp(tmp_path: Path, monkeypatch, capsys) -> None:
    """Before, T-MPC's line read `300 steps with the GP at its full budget`."""
    from gpmpc_ros.analysis import benchmarks

    timing = {'solve_ms': TIMING, 'gp_add_ms': TIMING, 'gp_size': 200}
    monkeypatch.setattr(benchmarks, 'controller_timing', lambda kind, steps: timing)
    monkeypatch.setattr(benchmarks, 'gp_refit_timing', lambda: TIMING)
    assert main(['bench', '--only', 'controller', '--steps', '3', '--out', str(tmp_path / 'b.json')]) == 0
    progress = [line for line in capsys.readouterr().err.splitlines() if line.startswith('[bench] ')]
    assert progress[:2] == ['[bench] gpmpc: 3 steps with the GP at its full budget',
                            '[bench] tmpc: 3 steps (nominal model, no GP)']


@pytest.mark.parametrize('timing, bars', [
    ({'solve_ms': TIMING, 'gp_add_ms': TIMING, 'gp_add_and_refit_ms': {'median': 40.0, 'p95': 60.0}, 'gp_size': 200},
     ['gpmpc step', 'tmpc step', 'GP add', 'GP add + inline refit', 'GP refit, full budget']),
    ({'solve_ms': TIMING, 'gp_add_ms': TIMING, 'gp_size': 200},   # no step refitted inline
     ['gpmpc step', 'tmpc step', 'GP add', 'GP refit, full budget']),
], ids=['with inline refits', 'without'])
def test_the_gp_update_times_are_in_the_json_and_the_png(tmp_path: Path, monkeypatch, timing: dict,
                                                         bars: list[str]) -> None:
    """Before, the PNG showed the controller steps alone, and the steps that refitted inline were dropped."""
    import json

    from gpmpc_ros.analysis import benchmarks

    monkeypatch.setattr(benchmarks, 'controller_timing', lambda kind, steps: timing)
    monkeypatch.setattr(benchmarks, 'gp_refit_timing', lambda: {'median': 150.0, 'p95': 470.0})
    out = tmp_path / 'b.json'
    assert main(['bench', '--only', 'controller', '--steps', '3', '--out', str(out)]) == 0
    result = json.loads(out.read_text())
    expected = {'add': TIMING, 'gp_size': 200, 'refit': {'median': 150.0, 'p95': 470.0}}
    if 'gp_add_and_refit_ms' in timing:
        expected['add_and_refit'] = timing['gp_add_and_refit_ms']
    assert result['gp_update_ms'] == expected
    assert list(_bars(result)) == bars
    assert (tmp_path / 'b.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
