"""What a stress run reads from and does to the live loop: process memory, the recorder's latest
messages, run-time parameters. Used from `gpmpc_ros.commands.loop` hooks."""
from __future__ import annotations

import sys
import time
from pathlib import Path

from gpmpc_ros.io.messages import NS_PER_S, stamp_to_ns

SERVICE_WAIT_S = 5.0  # [s] for a parameter service to answer


def rss_mb(pid: int) -> float | None:
    """Resident set size [MB] of a process from /proc/PID/status (VmRSS); None once it is gone."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    except (FileNotFoundError, ProcessLookupError):
        pass
    return None


def latest(recorder, topic: str, msg_class: type):
    """The newest `msg_class` message the recorder received on `topic`, deserialised; None before the first."""
    from rclpy.serialization import deserialize_message

    newest = recorder.latest.get(topic)
    return None if newest is None else deserialize_message(newest[1], msg_class)


def latest_stamp(recorder, topic: str, msg_class: type) -> float | None:
    """Header stamp [s] of the newest `msg_class` message the recorder received on `topic`."""
    msg = latest(recorder, topic, msg_class)
    return None if msg is None else stamp_to_ns(msg.header.stamp) / NS_PER_S


def diagnostics(recorder) -> dict[str, str]:
    """Key/values of the newest controller diagnostics the recorder received (empty before the first)."""
    from diagnostic_msgs.msg import DiagnosticArray

    array = latest(recorder, '/diagnostics', DiagnosticArray)
    return {} if array is None else {kv.key: kv.value for status in array.status for kv in status.values}


def set_parameter(recorder, node: str, name: str, value: str | float) -> None:
    """Set a parameter of a running node through its parameter service; raises if refused."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    client = recorder.create_client(SetParameters, f'/{node}/set_parameters')
    try:
        if not client.wait_for_service(timeout_sec=SERVICE_WAIT_S):
            raise RuntimeError(f'{node}: parameter service not available')
        request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        future = client.call_async(request)
        deadline = time.monotonic() + SERVICE_WAIT_S
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.005)
        if not future.done() or not future.result().results[0].successful:
            raise RuntimeError(f'{node}: setting {name}={value!r} failed')
    finally:
        recorder.destroy_client(client)


def progress(message: str) -> None:
    """One progress line on stderr."""
    print(f'[stress] {message}', file=sys.stderr, flush=True)
