"""The package: `import gpmpc_ros` runs BLAS on one thread (a too-late import says so); package.xml and
setup.py declare what the code imports; the test run's own environment (test/conftest.py)."""
import ast
import importlib.metadata
import json
import os
import re
import subprocess
import sys
from pathlib import Path
from xml.etree import ElementTree

import pytest

BLAS_VARS = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')
REPO = Path(__file__).resolve().parents[1]


def _import(code: str, **env: str) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if k not in BLAS_VARS}
    return subprocess.run([sys.executable, '-c', code], env={**clean, **env}, capture_output=True, text=True,
                          check=True)


def test_importing_the_package_first_sets_one_blas_thread_silently():
    done = _import('import gpmpc_ros, os, numpy; print(os.environ["OPENBLAS_NUM_THREADS"])')
    assert done.stdout.strip() == '1'
    assert 'RuntimeWarning' not in done.stderr


@pytest.mark.parametrize('env, warned', [({}, True), ({'OPENBLAS_NUM_THREADS': '2'}, False)])
def test_importing_it_after_numpy_warns_unless_the_threads_were_chosen(env, warned):
    done = _import('import numpy, gpmpc_ros', **env)
    assert ('imported after numpy' in done.stderr) == warned, done.stderr


def _imported_modules() -> set[str]:
    """Top-level names of the modules gpmpc_ros imports (absolute imports, anywhere in a file)."""
    names = set()
    for path in (REPO / 'gpmpc_ros').rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names.update(alias.name.split('.')[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names.add(node.module.split('.')[0])
    return names


def _ros_packages() -> set[str]:
    """ROS packages installed here: the ament index of AMENT_PREFIX_PATH and of this interpreter's prefix."""
    prefixes = [*filter(None, os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)), sys.prefix]
    return {marker.name for prefix in prefixes
            for marker in (Path(prefix) / 'share' / 'ament_index' / 'resource_index' / 'packages').glob('*')}


def test_every_ros_package_the_code_imports_is_an_exec_depend():
    """Before, rcl_interfaces and ament_index_python were imported but not declared."""
    ros = _ros_packages()
    assert {'rclpy', 'std_msgs'} <= ros, 'no ament index found'
    declared = {e.text for e in ElementTree.parse(REPO / 'package.xml').getroot().iter('exec_depend')}
    imported = _imported_modules() & ros
    assert imported - declared == set()


def test_every_install_requirement_is_imported_by_the_code():
    """Before, setuptools was one, which nothing imports."""
    setup = next(node for node in ast.walk(ast.parse((REPO / 'setup.py').read_text()))
                 if isinstance(node, ast.Call) and getattr(node.func, 'id', '') == 'setup')
    required = ast.literal_eval(next(k.value for k in setup.keywords if k.arg == 'install_requires'))
    provides: dict[str, set[str]] = {}
    for module, distributions in importlib.metadata.packages_distributions().items():
        for distribution in distributions:
            provides.setdefault(distribution.lower().replace('_', '-'), set()).add(module)
    imported = _imported_modules()
    unused = [r for r in required
              if not provides.get(re.split(r'[<>=!~ ;\[]', r)[0].lower().replace('_', '-'), set()) & imported]
    assert unused == []


PROBE = '''
import json, os, subprocess, sys
from hypothesis import given, strategies as st

@given(st.integers())
def test_hypothesis(n):
    pass

def test_probe(ros):
    context, _, _ = ros
    child = subprocess.run([sys.executable, '-c', 'import json, os; print(json.dumps(dict(os.environ)))'],
                           capture_output=True, text=True, check=True)
    print('PROBE', json.dumps({'context_domain': context.get_domain_id(), 'env': dict(os.environ),
                               'child': json.loads(child.stdout), 'logs': os.listdir(os.environ['ROS_LOG_DIR'])}))
'''


def test_the_run_forces_its_own_domain_and_localhost_and_writes_into_tmp(tmp_path):
    """A shell exporting a robot's domain, SUBNET and static peers: before, the tests kept them."""
    (tmp_path / 'tests').mkdir()
    (tmp_path / 'tests' / 'conftest.py').write_text((REPO / 'test' / 'conftest.py').read_text())
    (tmp_path / 'tests' / 'test_probe.py').write_text(PROBE)
    (tmp_path / 'cwd').mkdir()
    shell = {'ROS_DOMAIN_ID': '193', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET', 'ROS_STATIC_PEERS': '192.0.2.1',
             'ROS_LOG_DIR': str(tmp_path / 'shell_log')}
    done = subprocess.run([sys.executable, '-m', 'pytest', '-q', '-s', '-p', 'no:cacheprovider', str(tmp_path / 'tests')],
                          cwd=tmp_path / 'cwd', env={**os.environ, **shell}, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    [line] = [line for line in done.stdout.splitlines() if 'PROBE ' in line]
    probe = json.loads(line.split('PROBE ', 1)[1])
    for env in (probe['env'], probe['child']):  # the tests' process and the node processes they start
        assert env['ROS_DOMAIN_ID'] != '193' and env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
        assert 'ROS_STATIC_PEERS' not in env
        assert env['ROS_LOG_DIR'] == probe['env']['ROS_LOG_DIR'] != shell['ROS_LOG_DIR']
    assert probe['context_domain'] == int(probe['env']['ROS_DOMAIN_ID'])
    assert probe['logs'], 'the rcl log of the test process is not in ROS_LOG_DIR'
    scratch = Path(probe['env']['ROS_LOG_DIR']).parent
    assert Path(probe['env']['HYPOTHESIS_STORAGE_DIRECTORY']).parent == scratch
    assert not scratch.exists()  # removed at the end of the run
    assert list((tmp_path / 'cwd').iterdir()) == [] and not (tmp_path / 'shell_log').exists()


@pytest.mark.parametrize('pid, shell_domain, domain', [(1234, None, 134), (1234, '7', 134), (1234, '134', 135),
                                                       (1299, '199', 100)])
def test_the_run_domain_is_never_the_shell_s(pid, shell_domain, domain):
    from conftest import run_domain

    assert run_domain(pid, shell_domain) == domain


def test_the_suite_collects_without_the_bench_extra():
    """Before, test_reference.py's casadi import stopped the whole suite at collection."""
    code = ("import sys; sys.modules['casadi'] = None; import pytest; "
            "sys.exit(pytest.main(['-q', '-p', 'no:cacheprovider', '-rs', 'test/test_reference.py']))")
    done = subprocess.run([sys.executable, '-c', code], cwd=REPO, capture_output=True, text=True)
    # NO_TESTS_COLLECTED: the one module given was skipped (before: INTERRUPTED, a collection error)
    assert done.returncode == pytest.ExitCode.NO_TESTS_COLLECTED, done.stdout + done.stderr
    assert 'SKIPPED [1] test/test_reference.py' in done.stdout and 'CasADi' in done.stdout
