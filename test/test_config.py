"""Parameters files (`gpmpc_ros.io.config`): sections matched as rcl matches them, unknown names, file errors."""
from __future__ import annotations

import array
import math

import pytest
import yaml

from gpmpc_ros.io.config import RosArguments, load_params_file, naming, node_parameters, section_applies


@pytest.mark.parametrize('section, node, applies', [
    ('gyro_node', '/gyro_node', True),
    ('/gyro_node', '/gyro_node', True),
    ('gyro_node', '/robot/gyro_node', False),        # a name without a namespace is the root's node
    ('/robot/gyro_node', '/robot/gyro_node', True),
    ('robot/gyro_node', '/robot/gyro_node', True),
    ('/*/gyro_node', '/robot/gyro_node', True),
    ('/*/gyro_node', '/gyro_node', False),
    ('/**/gyro_node', '/gyro_node', True),
    ('/**/gyro_node', '/a/b/gyro_node', True),
    ('/other/gyro_node', '/robot/gyro_node', False),
    ('/robot/ctl', '/robot/gyro_node', False),
    ('/**', '/robot/gyro_node', False),               # shared by every node: not any one's own
    ('/robot/*', '/robot/gyro_node', False),
    ('/robot/**', '/robot/gyro_node', False),
])
def test_section_applies_as_rcl_matches_names(section, node, applies):
    assert section_applies(section, node) is applies


def _argv(tmp_path, content, *extra):
    path = tmp_path / 'p.yaml'
    path.write_text(yaml.safe_dump(content))
    return ['ctl', '--ros-args', '--params-file', str(path), *extra]


@pytest.mark.parametrize('content, node, unknown', [
    ({'ctl': {'ros__parameters': {'horizon': 5, 'horizn': 5}}}, '/ctl', ['horizn']),
    ({'/robot': {'ctl': {'ros__parameters': {'horizn': 5}}}}, '/robot/ctl', ['horizn']),
    ({'/robot/ctl': {'ros__parameters': {'horizn': 5}}}, '/robot/ctl', ['horizn']),
    ({'/**/ctl': {'ros__parameters': {'horizn': 5}}}, '/robot/ctl', ['horizn']),
    ({'/**': {'ros__parameters': {'horizn': 5}}}, '/ctl', []),               # shared
    ({'other': {'ros__parameters': {'horizn': 5}}}, '/ctl', []),
    # one node's section written twice, nested and flat: both count (rcl merges them)
    ({'/robot': {'ctl': {'ros__parameters': {'horizn': 5}}}, '/robot/ctl': {'ros__parameters': {'horizon': 5}}},
     '/robot/ctl', ['horizn']),
])
def test_unknown_parameters_of_the_sections_that_apply(tmp_path, content, node, unknown):
    assert RosArguments(_argv(tmp_path, content)).unknown_parameters(node, lambda name: name == 'horizon') == unknown


@pytest.mark.parametrize('rule, unknown', [('horizn:=5', ['horizn']), ('ctl:horizn:=5', ['horizn']),
                                           ('/robot/ctl:horizn:=5', ['horizn']), ('other:horizn:=5', []),
                                           ('horizon:=5', [])])
def test_unknown_parameters_of_p_rules(tmp_path, rule, unknown):
    argv = _argv(tmp_path, {'/**': {'ros__parameters': {}}}, '-p', rule)
    node = '/robot/ctl' if rule.startswith('/robot') else '/ctl'
    assert RosArguments(argv).unknown_parameters(node, lambda name: name == 'horizon') == unknown


def test_load_params_file_merges_a_node_written_twice(tmp_path):
    path = tmp_path / 'p.yaml'
    path.write_text(yaml.safe_dump({'/a': {'b': {'ros__parameters': {'x': 1}}}, '/a/b': {'ros__parameters': {'y': 2}}}))
    assert load_params_file(path) == {'/a/b': {'x': 1, 'y': 2}}


def test_naming_prefixes_a_value_error_with_the_file():
    with pytest.raises(ValueError, match=r'^p\.yaml: horizon: must be >= 1$'):
        with naming('p.yaml'):
            raise ValueError('horizon: must be >= 1')


SHARED_FIRST = {'/**': {'ros__parameters': {'y_c': 0.2}}, 'ctl': {'ros__parameters': {'kind': 'gpmpc'}}}


@pytest.mark.parametrize('node, rules, before, ignored, named', [
    ('/ctl', ['kind:=gpmcp'], False, 1,
     ["-p kind:=gpmcp: ROS 2 ignores it, {p}'s section ctl sets kind for /ctl and prevails; "
      'write -p ctl:kind:=gpmcp after --params-file {p}']),
    ('/ctl', ['kind:=gpmcp'], True, 1, ["-p kind:=gpmcp: ROS 2 ignores it, {p}'s section ctl sets kind"]),
    ('/ctl', ['ctl:kind:=tmpc'], True, 1, ['-p ctl:kind:=tmpc: ROS 2 ignores it', 'write -p ctl:kind:=tmpc after']),
    ('/ctl', ['ctl:kind:=tmpc'], False, 0, []),
    ('/ctl', ['y_c:=0.3', 'horizon:=5'], False, 0, []),      # the node's section does not set them
    ('/other', ['kind:=tmpc'], False, 0, []),
    ('/robot/ctl', ['kind:=tmpc'], False, 0, []),           # 'ctl' is the root's node
])
def test_shadowed_overrides_name_the_rule_the_file_and_the_fix(tmp_path, node, rules, before, ignored, named):
    p = [a for rule in rules for a in ('-p', rule)]
    argv = _argv(tmp_path, SHARED_FIRST)
    argv = [*argv[:2], *p, *argv[2:]] if before else [*argv, *p]
    found = RosArguments(argv).shadowed_overrides(node)
    assert len(found) == ignored and all(n.format(p=tmp_path / 'p.yaml') in '; '.join(found) for n in named), found


def test_shadowed_overrides_of_a_node_in_a_namespace_point_to_a_later_file(tmp_path):
    argv = _argv(tmp_path, {'/**': {'ros__parameters': {}}, '/robot': {'ctl': {'ros__parameters': {'kind': 'x'}}}},
                 '-p', 'kind:=tmpc')
    assert RosArguments(argv).shadowed_overrides('/robot/ctl')[0].endswith(
        f'set it in a /robot/ctl: section of a --params-file after {tmp_path / "p.yaml"}')


@pytest.mark.parametrize('content, named', [
    ({'controler_node': {'ros__parameters': {'kind': 'tmpc'}}}, True),      # misspelt: all of it dropped
    ({'/**': {'ros__parameters': {}}, 'gyro_node': {'ros__parameters': {}}}, True),
    ({'/**': {'ros__parameters': {'use_sim_time': True}}}, False),          # shared only
    ({'controller_node': {'ros__parameters': {}}}, False),
    ({'/**/controller_node': {'ros__parameters': {}}}, False),
])
def test_files_without_section_names_the_file_its_sections_and_the_node(tmp_path, content, named):
    found = RosArguments(_argv(tmp_path, content)).files_without_section('/controller_node')
    assert found == ([f'{tmp_path / "p.yaml"} has no section for /controller_node (its sections: '
                      f'{", ".join(content)}): none of its parameters apply to this node'] if named else [])


@pytest.mark.parametrize('content, expected', [
    ({'/**': {'ros__parameters': {'y_c': 0.3, 'horizon': 5}}, 'ctl': {'ros__parameters': {'horizon': 7}}},
     {'y_c': 0.3, 'horizon': 7}),
    ({'ctl': {'ros__parameters': {'horizon': 7}}, '/**': {'ros__parameters': {'horizon': 5}}}, {'horizon': 5}),
    ({'/**/ctl': {'ros__parameters': {'horizon': 7}}}, {'horizon': 7}),   # before: {} (replay ignored it)
    ({'/*': {'ros__parameters': {'horizon': 7}}}, {'horizon': 7}),
    ({'/ctl': {'ros__parameters': {'horizon': 7}}, 'other': {'ros__parameters': {'horizon': 5}}}, {'horizon': 7}),
    ({'/robot/ctl': {'ros__parameters': {'horizon': 7}}}, {}),             # another namespace's node
])
def test_node_parameters_reads_the_sections_rcl_applies_in_their_order(tmp_path, content, expected):
    path = tmp_path / 'p.yaml'
    path.write_text(yaml.safe_dump(content, sort_keys=False))
    assert node_parameters(path, 'ctl') == expected == node_parameters(path, '/ctl')


@pytest.mark.parametrize('text, value, same', [
    ('0.25', 0.25, True), ('abc', 2.0, False), ('1e-3', 0.001, True), ('1', 1.0, False), ('.nan', math.nan, True),
    ('15.0', 20, False), ('15', 15, True), ('true', True, True), ('1', True, False), ('gpmpc', 'gpmpc', True),
    ('1.5', '1.5', False), ('[1.0, 2.0]', array.array('d', [1.0, 2.0]), True), ('[1, 2]', [1.0, 2.0], False),
    ('[]', [0.5], False),
])
def test_a_rule_value_is_read_as_rcl_reads_it(text, value, same):
    """What `ignored_overrides` compares a -p value with: the value the node runs with."""
    from gpmpc_ros.io.config import _reads_as

    assert _reads_as(text, value) is same


#: Values as a user writes them in a params file, each read by rcl and by `node_parameters`.
RCL_TEXTS = ['1e-1', '2E5', '-1.5e+3', '.5e2', '1.0e-3', '0.25', '1.', 'inf', '-inf', '.inf', '7', '-3',
             'true', 'abc', "'1e-1'", '[1e-3, 2.5]', '[1, 2]']


@pytest.mark.parametrize('text', RCL_TEXTS)
def test_a_params_file_value_is_read_as_rcl_reads_it(ros, tmp_path, text):
    """PyYAML alone read `timeout: 1e-1` as a string, which replay then refused although the node took 0.1."""
    from rclpy.node import Node

    context, _, _ = ros
    path = tmp_path / 'p.yaml'
    path.write_text(f'probe_rcl:\n  ros__parameters:\n    value: {text}\n')
    node = Node('probe_rcl', context=context, cli_args=['--ros-args', '--params-file', str(path)],
                automatically_declare_parameters_from_overrides=True)
    try:
        rcl_value = node.get_parameter('value').value
    finally:
        node.destroy_node()
    ours = node_parameters(path, 'probe_rcl')['value']
    rcl_value = list(rcl_value) if not isinstance(rcl_value, (str, bool, int, float)) else rcl_value
    assert type(ours) is type(rcl_value) and (ours == rcl_value or ours != ours and rcl_value != rcl_value), \
        (ours, rcl_value)
