"""`gpmpc bench`: bad options are one line naming the option, before any work and with no output."""
from pathlib import Path

import pytest

from gpmpc_ros.cli import main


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
