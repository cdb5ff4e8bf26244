"""gpmpc stress two-hosts, shortened: the controller in its own network namespace answers images across the veth."""
import os
import shutil
import subprocess

import pytest

from gpmpc_ros.stress import two_hosts


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which('ip') is None, reason='needs root and iproute2')
def test_controller_answers_across_the_link_and_namespaces_go(tmp_path):
    r = two_hosts.run_two_hosts(out=tmp_path, duration_s=30.0)
    assert r['image_to_twist_ms']['n'] > 10, r
    assert r['link_bytes']['robot_tx'] > 100_000 and r['link_bytes']['robot_rx'] > 10_000, r
    assert (tmp_path / 'two_hosts.png').is_file()
    names = subprocess.run(['ip', 'netns', 'list'], capture_output=True, text=True).stdout
    assert two_hosts.ROBOT_NS not in names and two_hosts.OFFBOARD_NS not in names
