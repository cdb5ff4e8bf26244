"""YAML configuration files: one clear error naming the file when it is missing or malformed."""
from __future__ import annotations

import re
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import yaml


def load_yaml(path: str | Path) -> dict[str, Any]:
    """The mapping at the top of a YAML file.

    Raises:
        ValueError: the file is missing, unreadable, not text, not YAML, empty or not a mapping; the
            message names it.
    """
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ValueError(f'{path}: cannot read: {exc.strerror or exc}') from exc
    except UnicodeDecodeError as exc:
        raise ValueError(f'{path}: not a text file (byte {exc.start} is not UTF-8), not YAML') from exc
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark else ''
        raise ValueError(f'{path}: not valid YAML: {getattr(exc, "problem", None) or exc}{where}') from exc
    if data is None:
        raise ValueError(f'{path}: empty, expected a YAML mapping')
    if not isinstance(data, dict):
        raise ValueError(f'{path}: expected a mapping at the top level, got {type(data).__name__}')
    return data


@contextmanager
def naming(path: str | Path) -> Iterator[None]:
    """Prefix a ValueError raised inside with `path`: a bad value is reported with the file that set it."""
    try:
        yield
    except ValueError as exc:
        raise ValueError(f'{path}: {exc}') from None


def _parameter_sections(path: Path, data: dict, where: str) -> dict[str, dict[str, Any]]:
    """{node name: ros__parameters} of a (possibly namespace-nested) mapping, as rcl reads it."""
    sections: dict[str, dict[str, Any]] = {}
    for key, value in data.items():
        name = f'{where}/{key}' if where else str(key)
        if not isinstance(value, dict) or not value:
            raise ValueError(f'{path}: {name} must be a mapping with ros__parameters, got {value!r:.60}')
        if 'ros__parameters' in value:
            params = value['ros__parameters']
            if not isinstance(params, dict):
                raise ValueError(f'{path}: {name}.ros__parameters must be a mapping, got {params!r:.60}')
            sections[name] = {**sections.get(name, {}), **params}   # '/a: b:' and '/a/b:' are one node's
        else:
            sections.update(_parameter_sections(path, value, name))
    return sections


def load_params_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """The sections of a ROS 2 parameters file (`--params-file`): {node name or '/**': parameters}.

    Raises:
        ValueError: the file is missing, not YAML, empty, or not a mapping of node names to
            `ros__parameters` mappings; the message names the file and what is wrong.
    """
    path = Path(path)
    return _parameter_sections(path, load_yaml(path), '')


def node_parameters(path: str | Path, node: str) -> dict[str, Any]:
    """The parameters a node named `node` reads from a parameters file: '/**' overridden by its own section."""
    sections = load_params_file(path)
    merged: dict[str, Any] = {}
    for key in ('/**', node, f'/{node}'):
        merged.update(sections.get(key, {}))
    return merged


def section_applies(section: str, node: str) -> bool:
    """Whether a parameters-file section (or a `-p NODE:` prefix) names the node of fully qualified name `node`
    ('/robot/ctl'), as rcl matches them: a leading '/' implied, '*' one name token, '**' any number.

    Not a section whose node name is itself a wildcard ('/**', '/robot/*'): nodes share it, each declaring
    only some of its names.
    """
    tokens = [t for t in section.split('/') if t]
    if not tokens or tokens[-1] in ('*', '**'):
        return False
    pattern = ''.join('(?:/[^/]+)*' if t == '**' else '/[^/]+' if t == '*' else '/' + re.escape(t) for t in tokens)
    return re.fullmatch(pattern, node) is not None


def unknown_parameters(argv: Sequence[str], node: str, declared: Callable[[str], bool]) -> list[str]:
    """Parameters a command line sets for the node of fully qualified name `node` that it does not declare
    (rcl ignores them without a word: a misspelt `horizn` ran the default horizon).

    Counted: the sections of every `--params-file` that apply to the node (`section_applies`: 'ctl',
    '/robot/ctl', '/robot: ctl:', '/**/ctl'), and `-p [NODE:]NAME:=VALUE` rules for it.
    """
    names: list[str] = []
    for flag, value in zip(argv, argv[1:]):
        if flag == '--params-file':
            names += [name for key, params in load_params_file(value).items() if section_applies(key, node)
                      for name in params]
        elif flag in ('-p', '--param') and ':=' in value:
            target, _, name = value.split(':=', 1)[0].rpartition(':')
            names += [name] if not target or section_applies(target, node) else []
    return sorted({name for name in names if not declared(name)})


def check_params_files(argv: Sequence[str]) -> None:
    """Validate every `--params-file PATH` of a ROS command line (rcl's own error is a traceback).

    Raises:
        ValueError: from `load_params_file`, naming the first bad file.
    """
    for flag, value in zip(argv, argv[1:]):
        if flag == '--params-file':
            load_params_file(value)
