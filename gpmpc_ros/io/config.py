"""YAML configuration files: one clear error naming the file when it is missing or malformed."""
from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NamedTuple

import yaml


class RclLoader(yaml.SafeLoader):
    """YAML read as rcl reads parameter values: `1e-3`, `2E5` and `inf` are doubles, as C's strtod reads
    them (PyYAML's YAML 1.1 wants a dot in a float, and read `timeout: 1e-1` as a string)."""


RclLoader.add_implicit_resolver(
    'tag:yaml.org,2002:float',
    re.compile(r'^[-+]?(?:(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)[eE][-+]?[0-9]+|inf(?:inity)?|nan)$', re.IGNORECASE),
    list('-+0123456789.iInN'))


def read_yaml(text: str) -> Any:
    """`text` parsed as rcl parses a parameter file or a `-p` value (`RclLoader`)."""
    return yaml.load(text, Loader=RclLoader)   # a SafeLoader: no arbitrary objects


def load_yaml(path: str | Path) -> dict[str, Any]:
    """The mapping at the top of a YAML file.

    Raises:
        ValueError: the file is missing, unreadable, not text, not YAML, empty or not a mapping; the
            message names it.
    """
    path = Path(path)
    try:
        data = read_yaml(path.read_text())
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


def node_parameters(params: str | Path | Mapping[str, Mapping[str, Any]], node: str) -> dict[str, Any]:
    """The parameters the node `node` ('ctl', '/ctl' or '/robot/ctl') reads from a parameters file (its path,
    or its sections as `load_params_file` read them): every section that matches it as rcl matches them
    ('/**', '/**/ctl', 'ctl', ...), each over the ones before."""
    name = node if node.startswith('/') else f'/{node}'
    sections = params if isinstance(params, Mapping) else load_params_file(params)
    merged: dict[str, Any] = {}
    for section, values in sections.items():
        if _matches(section, name):
            merged.update(values)
    return merged


def _matches(section: str, node: str) -> bool:
    """Whether a section (or a `-p NODE:` prefix) matches the node of fully qualified name `node`, as rclpy
    matches them: a leading '/' implied, '*' one name token, '**' any number."""
    tokens = [t for t in section.split('/') if t]
    pattern = ''.join('(?:/[^/]+)*' if t == '**' else '/[^/]+' if t == '*' else '/' + re.escape(t) for t in tokens)
    return re.fullmatch(pattern, node) is not None


def _shared(section: str) -> bool:
    """Whether a section's node name is itself a wildcard ('/**', '/robot/*'): nodes share it."""
    tokens = [t for t in section.split('/') if t]
    return not tokens or tokens[-1] in ('*', '**')


def section_applies(section: str, node: str) -> bool:
    """Whether a parameters-file section (or a `-p NODE:` prefix) names the node of fully qualified name `node`
    ('/robot/ctl'): `_matches`, as 'ctl', '/robot/ctl', '/robot: ctl:', '/**/ctl' do.

    Not a `_shared` section: each node declares only some of its names.
    """
    return not _shared(section) and _matches(section, node)


class _Assignment(NamedTuple):
    """Parameters a ROS command line sets for one section: a `--params-file`'s (`path`) or a `-p` rule's (`rule`)."""

    section: str              # the node name they are set for: a file's section, a rule's NODE, '/**' for a rule
    names: tuple[str, ...]    # none for an empty section, which rcl still names (and so orders, see below)
    path: str = ''
    rule: str = ''


class RosArguments:
    """The parameter assignments of a ROS command line (`--params-file`, `-p`), each file read once.

    rcl ignores without a word what applies to no declared parameter, and a `-p` that a file prevails
    over; the methods say which, for a node of fully qualified name `node`.
    """

    def __init__(self, argv: Sequence[str]) -> None:
        """Read every `--params-file` of `argv`, in order.

        Raises:
            ValueError: from `load_params_file`, naming the first bad file (rcl's own error is a traceback).
        """
        self.assignments: list[_Assignment] = []
        self.files: dict[str, list[str]] = {}   # path -> its sections, empty ones included
        for flag, value in zip(argv, argv[1:]):
            if flag == '--params-file':
                sections = load_params_file(value)
                self.files[value] = list(sections)
                self.assignments += [_Assignment(section, tuple(params), path=value)
                                     for section, params in sections.items()]
            elif flag in ('-p', '--param') and ':=' in value:
                target, _, name = value.split(':=', 1)[0].rpartition(':')
                self.assignments.append(_Assignment(target or '/**', (name,), rule=value))

    def unknown_parameters(self, node: str, declared: Callable[[str], bool]) -> list[str]:
        """Parameters set for `node` that it does not declare (a misspelt `horizn` ran the default horizon).

        Counted: the sections of every `--params-file` that apply to the node (`section_applies`: 'ctl',
        '/robot/ctl', '/robot: ctl:', '/**/ctl'), and `-p [NODE:]NAME:=VALUE` rules for it.
        """
        return sorted({name for a in self.assignments
                       if section_applies(a.section, node) or (a.rule and a.section == '/**')
                       for name in a.names if not declared(name)})

    def shadowed_overrides(self, node: str) -> list[str]:
        """Why each `-p` rule for `node` that a `--params-file` overrides is ignored, and what to write
        instead; one sentence per rule.

        rclpy applies the sections that match the node in the order their names first appear on the command
        line, each over the ones before, and within a section the last assignment (measured on Jazzy; 'ctl'
        and '/ctl' are two sections). So a `-p NAME:=VALUE` (section '/**') loses to the node's own section of
        a file that also names '/**' first (config/*.yaml), whatever their order, and a `-p NODE:NAME:=VALUE`
        loses to a file after it; it prevails after the file. A node in a namespace has no such form (rcl's
        NODE is a bare name: the root's node), only a later file.
        """
        namespace, _, node_name = node.rpartition('/')
        reasons = []
        for rule, winner in self._rules_and_winners(node):
            if winner.path:
                (name,), value = rule.names, rule.rule.split(':=', 1)[1]
                instead = (f'write -p {node_name}:{name}:={value} after --params-file {winner.path}' if not namespace
                           else f'set it in a {node}: section of a --params-file after {winner.path}')
                reasons.append(f'-p {rule.rule}: ROS 2 ignores it, {winner.path}\'s section {winner.section} sets '
                               f'{name} for {node} and prevails; {instead}')
        return reasons

    def ignored_overrides(self, node: str, value_of: Callable[[str], Any]) -> list[str]:
        """Why each `-p` rule for `node` that prevails (`shadowed_overrides` names the others) did not set its
        parameter, from the value the node runs with (`value_of(name)`; None: not declared, which
        `unknown_parameters` says).

        rcl drops a rule whose value is of another type than the file's for that name (`timeout:=fast`,
        `horizon:=15.0` after config/*.yaml): the node starts on the file's value without a word.
        """
        reasons = []
        for rule, winner in self._rules_and_winners(node):
            (name,), text = rule.names, rule.rule.split(':=', 1)[1]
            actual = value_of(name) if winner is rule else None
            if actual is not None and not _reads_as(text, actual):
                reasons.append(f'-p {rule.rule}: ROS 2 ignored it ({text!r} is not of the type of the value '
                               f'{actual!r} that a --params-file gives {name}); {node} runs with {actual!r}')
        return reasons

    def _rules_and_winners(self, node: str) -> list[tuple[_Assignment, _Assignment]]:
        """Each `-p` rule for `node`, with the assignment rclpy applies to its name (see `shadowed_overrides`)."""
        sections: dict[str, dict[str, _Assignment]] = {}   # in the order rclpy applies them
        for a in self.assignments:
            sections.setdefault(a.section, {}).update(dict.fromkeys(a.names, a))
        applied: dict[str, _Assignment] = {}
        for section, params in sections.items():
            if _matches(section, node):
                applied.update(params)
        return [(rule, applied[rule.names[0]]) for rule in self.assignments
                if rule.rule and _matches(rule.section, node)]

    def files_without_section(self, node: str) -> list[str]:
        """A sentence for each `--params-file` that names nodes but not `node` (a misspelt `controler_node:`
        drops every parameter it sets without a word); files of only shared sections ('/**') are not named."""
        return [f'{path} has no section for {node} (its sections: {", ".join(sections)}): '
                f'none of its parameters apply to this node'
                for path, sections in self.files.items()
                if not all(map(_shared, sections)) and not any(section_applies(s, node) for s in sections)]


def _reads_as(text: str, value: Any) -> bool:
    """Whether a `-p` rule's value `text` is `value` as rcl reads both (YAML, a double `1e-3` included)."""
    try:
        parsed = read_yaml(text)
    except yaml.YAMLError:
        parsed = text
    return _same(parsed, value)


def _same(parsed: Any, value: Any) -> bool:
    if isinstance(value, bool) or isinstance(value, str):
        return type(parsed) is type(value) and parsed == value
    if isinstance(value, int):
        return type(parsed) is int and parsed == value
    if isinstance(value, float):
        return type(parsed) is float and (parsed == value or (math.isnan(parsed) and math.isnan(value)))
    items = list(value)   # an array parameter (rclpy: a list or an array.array)
    return isinstance(parsed, list) and len(parsed) == len(items) and all(map(_same, parsed, items))


#: "..., at /project/src/parse.c:391": where in rcl's C sources an error was raised.
_RCL_SOURCE = re.compile(r', at [^,]*:\d+')
#: rcl's line of a YAML error (1-based): "at line_num 3", "at line 3".
_RCL_LINE = re.compile(r' at line(?:_num)? (\d+)')
_RCL_PARSE = re.compile(r"Couldn't parse (params file|parameter override rule): '(?:--params-file )?(.*?)'\. "
                        r"Error: (.*)", re.S)


def _as_floats(text: str) -> str | None:
    """`text` ('name: [1, 3, 0.5]' or 'name:=[1, 3, 0.5]') with its list's numbers written as floats, if it is one."""
    name, sep, value = text.partition(':=') if ':=' in text else text.partition(':')
    try:
        items = read_yaml(value)
    except yaml.YAMLError:
        return None
    if not (sep and isinstance(items, list) and items
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in items)):
        return None
    return f'{name}{sep}{" " if sep == ":" else ""}[{", ".join(str(float(v)) for v in items)}]'


def rcl_error_text(message: str) -> str:
    """rcl's error for a command line it cannot parse as one line: the file and line, or the -p rule, and why.

    e.g. "failed to initialize rcl: Couldn't parse params file: '--params-file p.yaml'. Error: Sequence
    should be of same type. Value type 'double' do not belong at line_num 3, at /project/src/parse.c:391"
    -> "p.yaml line 3 (Q: [1, 3, 0.5]): a list mixes types, rcl takes one per list (Value type 'double' do not
    belong); write Q: [1.0, 3.0, 0.5]"; other errors as "<file> line <n> (<line>): rcl cannot read this
    parameter (<rcl's reason>)".
    """
    text = _RCL_SOURCE.sub('', message).removeprefix('failed to initialize rcl: ').strip()
    match = _RCL_PARSE.match(text)
    if match is None:
        return text
    kind, where, error = match.groups()
    line = _RCL_LINE.search(error)
    error = _RCL_LINE.sub('', error).rstrip('. ')
    source = where.removeprefix('-p ')
    if kind == 'params file' and line is not None:
        try:
            source = Path(where).read_text().splitlines()[int(line.group(1)) - 1].strip()
        except (OSError, UnicodeDecodeError, IndexError):
            source = ''
        where = f'{where} line {line.group(1)}' + (f' ({source})' if source else '')
    if not error.startswith('Sequence should be of same type'):
        return f'{where}: rcl cannot read this parameter ({error})'
    fix = _as_floats(source)
    rcl_says = error.removeprefix('Sequence should be of same type. ')
    return (f'{where}: a list mixes types, rcl takes one per list ({rcl_says}); '
            + (f'write {fix}' if fix else 'write every number of a float list as a float (1.0, 3.0, ...)'))
