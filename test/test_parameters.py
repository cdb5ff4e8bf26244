"""io.parameters: the nodes declare the table's parameters, and `gpmpc replay --params` takes a parameters
file exactly when the nodes take it (before, it took NaN or 1000 s timeouts and misspelt names without a word)."""
import math

import pytest
import yaml
from rclpy.parameter import Parameter

from gpmpc_ros.commands.loop import config_file
from gpmpc_ros.commands.replay import replay_parts
from gpmpc_ros.core.controller import KINDS, SCENARIOS
from gpmpc_ros.io.config import node_parameters
from gpmpc_ros.io.parameters import GYRO, PERCEPTION, RCLPY, controller_table, tag_id_spec
from gpmpc_ros.nodes.common import descriptor
from gpmpc_ros.nodes.controller_node import ControllerNode
from gpmpc_ros.nodes.gyro_node import GyroNode
from gpmpc_ros.nodes.perception_node import PerceptionNode

NODES = {'perception_node': (PerceptionNode, PERCEPTION), 'gyro_node': (GyroNode, GYRO),
         'controller_node': (ControllerNode, controller_table())}


@pytest.mark.parametrize('node', NODES)
def test_each_node_declares_the_parameters_of_its_table(ros, node):
    context, _, _ = ros
    make, specs = NODES[node]
    specs = {**specs, 'tag_id': tag_id_spec('tag36h11', 587)} if node == 'perception_node' else specs
    made = make(context=context)
    try:
        assert sorted(made.get_parameters_by_prefix('')) == sorted({**specs, **RCLPY})
        for name, spec in specs.items():
            declared, expected = made.describe_parameter(name), descriptor(spec)
            assert [getattr(declared, f) for f in ('description', 'read_only', 'additional_constraints',
                                                   'floating_point_range', 'integer_range')] == \
                [getattr(expected, f) for f in ('description', 'read_only', 'additional_constraints',
                                                'floating_point_range', 'integer_range')], name
            value = made.get_parameter(name).value
            assert (list(value) if isinstance(spec.default, list) else value) == spec.default, name
    finally:
        made.destroy_node()


@pytest.mark.parametrize('scenario', SCENARIOS)
@pytest.mark.parametrize('kind', KINDS)
def test_every_presets_controller_table_has_the_same_names_types_and_ranges(scenario, kind):
    """So one check against the default preset's table is the check of any preset's values."""
    base, table = controller_table(), controller_table(scenario, kind)
    assert list(table) == list(base)
    for name, spec in table.items():
        other = base[name]
        assert type(spec.default) is type(other.default), name
        if isinstance(spec.default, list):
            assert {type(v) for v in spec.default} == {type(v) for v in other.default}, name
        assert (spec.low, spec.high, spec.choices, spec.read_only) == (other.low, other.high, other.choices,
                                                                     other.read_only), name


#: node -> values set in its section of config/sim.yaml.
CASES = [
    ('controller_node', {'timeout': math.nan}), ('controller_node', {'timeout': 1000.0}),
    ('controller_node', {'timeout': 'abc'}), ('controller_node', {'timeout': 1}),
    ('controller_node', {'timeout': 5.000001}), ('controller_node', {'timeout': 0.5}),   # rclpy's tolerance at the end
    ('controller_node', {'horizon': 20.0}), ('controller_node', {'horizon': 200}), ('controller_node', {'horizon': -3}),
    ('controller_node', {'scenario': 'foo'}), ('controller_node', {'scenario': 'table1'}),
    ('controller_node', {'deadline_fallback': 'zero'}), ('controller_node', {'deadline_fallback': 'stop'}),
    ('controller_node', {'solve_ahead': 1}), ('controller_node', {'gp_budget': 0}), ('controller_node', {'b1': -1.0}),
    ('controller_node', {'Q': [1.0, 2.0, 0.3, 0.0, 0.0]}), ('controller_node', {'Q': [1, 2, 0, 0, 0]}),
    ('controller_node', {'R': ['a', 'b']}), ('controller_node', {'goal_tolerance': [0.01, 0.01]}),
    ('controller_node', {'kind': 'tmpc', 'gp_file': 'gp.npz'}),
    ('controller_node', {'latency_budget': 0.02, 'use_sim_time': True}), ('controller_node', {'latency_budget': 0.02}),
    ('gyro_node', {'initial_heading': math.nan}), ('gyro_node', {'initial_heading': -math.pi / 6}),
    ('gyro_node', {'report_calibration': 'yes'}), ('gyro_node', {'bias_duration': 60.0}),
    ('gyro_node', {'max_still_rate': 0.0}),
    ('perception_node', {'tag_id': 586}), ('perception_node', {'tag_id': 587}), ('perception_node', {'tag_id': 'zero'}),
    ('perception_node', {'family': 'tag16h5', 'tag_id': 29}), ('perception_node', {'family': 'tag16h5', 'tag_id': 30}),
    ('perception_node', {'quad_decimate': 4}), ('perception_node', {'family': 'tag99'}),
    ('perception_node', {'roi_margin': -3.0}), ('perception_node', {'nthreads': 0}),
]


@pytest.mark.parametrize('node, values', CASES, ids=lambda v: str(v))
def test_replay_takes_a_value_exactly_when_the_node_does(ros, tmp_path, node, values):
    context, _, _ = ros
    data = yaml.safe_load(config_file('sim.yaml').read_text())
    data[node]['ros__parameters'].update(values)
    path = tmp_path / 'params.yaml'
    path.write_text(yaml.safe_dump(data))
    make, specs = NODES[node]
    overrides = [Parameter(name, value=value) for name, value in node_parameters(path, node).items()
                 if name in specs or name in RCLPY]   # as rcl hands the node its sections
    try:
        make(context=context, parameter_overrides=overrides).destroy_node()
        node_takes = True
    except Exception:   # rclpy's ParameterException, the node's ValueError
        node_takes = False
    try:
        replay_parts(path)
        error = None
    except ValueError as exc:
        error = str(exc)
    assert (error is None) == node_takes, error
    if error is not None:
        assert error.startswith(f'{path}: {node}: ') and any(name in error for name in values), error


@pytest.mark.parametrize('section, values, error', [
    ('controller_node', {'horizn': 5}, 'controller_node: unknown parameter(s) horizn; controller_node declares: '),
    ('perception_node', {'quad_decimat': 4.0}, 'perception_node: unknown parameter(s) quad_decimat; '),
    ('/**/gyro_node', {'bias_durtion': 1.0}, 'gyro_node: unknown parameter(s) bias_durtion; '),
    ('/**', {'not_a_parameter': 1}, None),   # a shared section's: each node takes only the names it declares
])
def test_replay_refuses_a_name_a_nodes_own_section_sets_and_it_does_not_declare(tmp_path, section, values, error):
    data = yaml.safe_load(config_file('sim.yaml').read_text())
    data.setdefault(section, {'ros__parameters': {}})['ros__parameters'].update(values)
    path = tmp_path / 'params.yaml'
    path.write_text(yaml.safe_dump(data))
    if error is None:
        replay_parts(path)
        return
    with pytest.raises(ValueError) as raised:
        replay_parts(path)
    assert str(raised.value).startswith(f'{path}: {error}'), raised.value
