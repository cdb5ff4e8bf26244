"""`gpmpc`: Ctrl-C is one line and exit 130 at any time, also while the parser imports the commands."""
import pytest

from gpmpc_ros import cli


@pytest.mark.parametrize('argv, line', [
    (['paper', '--steps', '2'], 'gpmpc paper: interrupted'),
    (['bench', '--only', 'controller'], 'gpmpc bench: interrupted'),
    (['--help'], 'gpmpc: interrupted'),   # no command named yet
    ([], 'gpmpc: interrupted'),
])
def test_ctrl_c_while_the_commands_are_imported_is_one_line_and_exit_130(monkeypatch, capsys, argv: list[str],
                                                                         line: str) -> None:
    """Before, Ctrl-C in the first ~1.5 s (build_parser's imports) printed a KeyboardInterrupt traceback."""
    def interrupted(name: str):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli.importlib, 'import_module', interrupted)
    assert cli.main(argv) == 130
    assert capsys.readouterr().err.strip().splitlines() == [line]
