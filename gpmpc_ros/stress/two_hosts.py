"""Item 6, two hosts: the controller in one network namespace, sim robot, perception and gyro in
another, joined by a veth pair; Fast DDS discovers across it. Needs root (`ip netns`).

The loop itself (its recorder included) runs in the robot namespace as a child process
(`python -m gpmpc_ros.stress.two_hosts OUT DURATION`); the controller is started inside the
offboard namespace with a UDP-only Fast DDS profile, so its traffic cannot take shared memory.
The namespaces are deleted afterwards, always.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from gpmpc_ros.io.output import output_directory, write_json

ROBOT_NS, OFFBOARD_NS = 'gpmpc_robot', 'gpmpc_offboard'
ROBOT_IP, OFFBOARD_IP = '10.231.0.1', '10.231.0.2'  # /30, only inside these namespaces
UDP_ONLY_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors><transport_descriptor><transport_id>udp</transport_id><type>UDPv4</type>
  </transport_descriptor></transport_descriptors>
  <participant profile_name="offboard" is_default_profile="true"><rtps>
    <userTransports><transport_id>udp</transport_id></userTransports>
    <useBuiltinTransports>false</useBuiltinTransports>
  </rtps></participant>
</profiles>
"""


def _ip(*args: str) -> None:
    subprocess.run(['ip', *args], check=True, capture_output=True, text=True)


def create_namespaces() -> None:
    """Two namespaces joined by a veth pair, loopback and multicast routed on the link."""
    _ip('netns', 'add', ROBOT_NS)
    _ip('netns', 'add', OFFBOARD_NS)
    _ip('link', 'add', 'gpmpc_r', 'netns', ROBOT_NS, 'type', 'veth', 'peer', 'name', 'gpmpc_o', 'netns', OFFBOARD_NS)
    for ns, dev, ip in ((ROBOT_NS, 'gpmpc_r', ROBOT_IP), (OFFBOARD_NS, 'gpmpc_o', OFFBOARD_IP)):
        _ip('-n', ns, 'link', 'set', 'lo', 'up')
        _ip('-n', ns, 'addr', 'add', f'{ip}/30', 'dev', dev)
        _ip('-n', ns, 'link', 'set', dev, 'up', 'multicast', 'on')
        _ip('-n', ns, 'route', 'add', '224.0.0.0/4', 'dev', dev)  # DDS discovery multicast


def delete_namespaces() -> None:
    """Delete both namespaces (and with them the veth pair); missing ones are fine."""
    for ns in (ROBOT_NS, OFFBOARD_NS):
        subprocess.run(['ip', 'netns', 'del', ns], capture_output=True)


def plot_latency(latency_ms: np.ndarray, path: Path) -> None:
    """Histogram and sorted values of the image -> Twist latencies across the link."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(latency_ms, bins=60, color='tab:blue')
    for q, ls in ((50, '-'), (95, '--'), (99, ':')):
        ax.axvline(np.percentile(latency_ms, q), color='k', ls=ls, lw=1, label=f'p{q} {np.percentile(latency_ms, q):.0f} ms')
    ax.set_xlabel('image stamp -> command received back on the robot side [ms]')
    ax.set_ylabel('commands')
    ax.set_title(f'image -> Twist across the veth link (n = {latency_ms.size})')
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_two_hosts(*, out: Path, duration_s: float = 60.0) -> dict:
    """Create the namespaces, run the loop across them, delete them; writes out/two_hosts.json and .png."""
    from gpmpc_ros.io.runs import load_run

    if not duration_s > 0:
        raise ValueError(f'duration_s: must be > 0, got {duration_s}')
    output_directory(out)
    loop_out = out / 'two_hosts_loop'
    delete_namespaces()  # left over from a killed run
    try:
        create_namespaces()
        child = subprocess.run(['ip', 'netns', 'exec', ROBOT_NS, sys.executable, '-m', 'gpmpc_ros.stress.two_hosts',
                                str(loop_out), str(duration_s)], check=False)
        link = json.loads(subprocess.run(['ip', '-n', ROBOT_NS, '-s', '-j', 'link', 'show', 'gpmpc_r'], check=True,
                                         capture_output=True, text=True).stdout)[0]['stats64']
    finally:
        delete_namespaces()
    summary = json.loads((loop_out / 'summary.json').read_text())
    latency = load_run(loop_out / 'loop_bag').command_delay_ms
    if latency.size:
        plot_latency(latency, out / 'two_hosts.png')
    report = {'link': f'{ROBOT_NS} {ROBOT_IP}/30 <-> {OFFBOARD_NS} {OFFBOARD_IP}/30 (veth)', 'exit_code': child.returncode,
              'link_bytes': {'robot_tx': link['tx']['bytes'], 'robot_rx': link['rx']['bytes']},
              'converged': summary.get('converged'), 'image_to_twist_ms': summary.get('image_to_twist_ms'),
              'time_to_tolerance_s': summary.get('time_to_tolerance_s'), 'nodes_died': summary.get('nodes_died'),
              'loop_dir': str(loop_out)}
    write_json(out / 'two_hosts.json', report)
    return report


def _child(out: Path, duration_s: float) -> int:
    """Inside the robot namespace: the real-time loop with the controller offboard."""
    from gpmpc_ros.commands.loop import NodeLaunch, run_loop

    out.mkdir(parents=True, exist_ok=True)
    profile = out / 'fastdds_udp_only.xml'
    profile.write_text(UDP_ONLY_PROFILE)
    offboard = NodeLaunch(prefix=('ip', 'netns', 'exec', OFFBOARD_NS),
                          env={'FASTRTPS_DEFAULT_PROFILES_FILE': str(profile)})
    result = run_loop(duration_s=duration_s, out=out, real_time=True, stop_when_reached_s=2.0, progress=True,
                      env={'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET',
                           'ROS_STATIC_PEERS': f'{ROBOT_IP};{OFFBOARD_IP}'},
                      launch={'controller_node': offboard})
    return 0 if result.summary.get('converged') and not result.died else 1


if __name__ == '__main__':
    sys.exit(_child(Path(sys.argv[1]), float(sys.argv[2])))
