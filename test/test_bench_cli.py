"""`gpmpc bench`: bad options are one line naming the option, before any work and with no output;
the summary PNG."""
from pathlib import Path

import pytest

from gpmpc_ros.cli import main
from gpmpc_ros.commands.bench import _plot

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


@pytest.mark.parametrize('with_reference', [False, True])
def test_the_summary_png_is_written_with_or_without_the_reference(tmp_path: Path, with_reference: bool) -> None:
    result = {'controller_step_ms': {'gpmpc': TIMING, 'tmpc': TIMING}}
    if with_reference:
        result['reference_solver'] = {'ilqr_step_ms': TIMING, 'step_ms': TIMING, 'input_bounded': {'step_ms': TIMING},
                                      'cost_ratios': [1.4, 35.3, 1.0], 'cost_ratio': 12.6, 'cost_ratio_median': 1.4}
    _plot(result, tmp_path / 'bench.png')
    assert (tmp_path / 'bench.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
