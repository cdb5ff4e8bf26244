"""`gpmpc loop`: the four nodes as OS processes over DDS, closing the loop on the simulated robot.

The nodes run on their own ROS_DOMAIN_ID with localhost-only discovery; an in-process recorder
writes every topic to an MCAP bag; at the end the run is judged from the recorded feature and
heading and its figures and summary.json are written.
"""
from __future__ import annotations

import argparse
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import yaml

from gpmpc_ros.analysis.run_summary import plot_run, summarise
from gpmpc_ros.cli import check_option, stop_on_sigterm
from gpmpc_ros.io.bags import BagWriter, header_stamp, read_messages
from gpmpc_ros.io.config import load_yaml
from gpmpc_ros.io.messages import NS_PER_S
from gpmpc_ros.io.output import json_text, output_directory, write_json
from gpmpc_ros.io.runs import CMD_VEL, COMMAND, FEATURE, HEADING, load_run

NODES = ('sim_robot_node', 'perception_node', 'gyro_node', 'controller_node')
IMAGE_TOPICS = r'image_raw$'
STOP_GRACE_S = 5.0  # [s] after SIGINT before terminate, and again before kill
#: Each node starts under this prefix: SIGTERM when the process that started it dies, so a `gpmpc loop`
#: killed by SIGKILL (a CI timeout, the OOM killer) leaves no node publishing on its domain for good.
WITH_PARENT = ('setpriv', '--pdeathsig', 'TERM') if shutil.which('setpriv') else ()
START_UP_LIMIT_S = 60.0  # [s] wall time the nodes may take to the first feature
#: Fast DDS' well-known ports, 7400 + 250 * domain + 11 + 2 * participant, must fit in 16 bits (the ROS 2
#: "About Domain ID" page): 232 is the highest domain. rcl refuses a negative one with a RuntimeError,
#: and Fast DDS a higher one with a line on stdout only.
MAX_DOMAIN_ID = 232
DIAGNOSTICS = '/diagnostics'
#: What the loop's judge (`load_run`) and the latency figures (`last_diagnostics`) read.
JUDGED_TOPICS = '^(' + '|'.join(re.escape(topic) for topic in (FEATURE, HEADING, COMMAND, DIAGNOSTICS)) + ')$'
#: What each node publishes that the recorder follows: a node none of whose recorded topics has a
#: publisher yet has not come up (each creates its publishers at the end of its start-up).
NODE_OUTPUTS = {'sim_robot_node': ('/camera/color/camera_info', '/odom', '/imu'),
                'perception_node': (FEATURE, '/gpmpc/corners'), 'gyro_node': (HEADING,),
                'controller_node': (CMD_VEL, COMMAND, DIAGNOSTICS)}
#: Topics of perception, gyro and controller that the recorder subscribes before the sim starts.
AWAITED_OUTPUTS = {topic for node in NODES[1:] for topic in NODE_OUTPUTS[node]}
MATCH_SETTLE_S = 0.5  # [s] after the recorder found them: for the nodes to match each other
#: [s wall] lock-step: a node whose per-frame output has not advanced for this long has stalled, and the run
#: ends naming it. Twice the sim's lockstep_timeout (config/sim.yaml), which a slow inline GP refit may take.
STALL_S = 20.0
#: Each node's per-frame output (stamped with its frame), in the order a frame passes the nodes.
FRAME_OUTPUTS = {'sim_robot_node': '/camera/color/camera_info', 'perception_node': FEATURE,
                 'gyro_node': HEADING, 'controller_node': COMMAND}
# [s] real time: a 33 ms frame less perception (~5 ms), the sim and DDS on the same two cores
REAL_TIME_SOLVE_BUDGET_S = 0.010
REAL_TIME_COLD_SOLVE_BUDGET_S = 0.1  # [s] a cold solve's: its command must go out before the 0.25 s input timeout
# [s] real time, from the image's stamp: a frame that reaches the controller late gets fewer iterations
REAL_TIME_LATENCY_BUDGET_S = 0.020

# Per scenario: node parameters on top of config/sim.yaml (the experiment).
SCENARIOS: dict[str, dict[str, dict[str, object]]] = {
    'experiment': {},
    'table1': {  # Table 1: o0 = [0.5, 0.1, 0, 0, 0] at T = 0.05 s; a wider camera keeps o* = (-0.5, 0.35) in view
        'sim_robot_node': {'plant': 'table1', 'initial_state': [0.5, 0.1, 0.0, 0.0, 0.0], 'frame_rate': 20.0,
                           'fx': 380.0, 'fy': 380.0, 'cx': 320.0, 'cy': 240.0, 'tag_size': 0.12},
        'gyro_node': {'initial_heading': 0.0},
        'controller_node': {'scenario': 'table1'},
    },
}


PACKAGE = 'gpmpc_ros'
PACKAGE_ROOT = Path(__file__).resolve().parents[2]  # the source tree; site-packages when installed


def install_prefixes() -> list[Path]:
    """Where the package may be installed, each holding share/gpmpc_ros and lib/gpmpc_ros.

    The prefix of the running code's own site-packages first, then the interpreter's (pip's
    data_files; the PyPI ROS wheels set no AMENT_PREFIX_PATH), then ament_index's (colcon, apt).
    """
    prefixes = [PACKAGE_ROOT.parents[2]] if PACKAGE_ROOT.name in ('site-packages', 'dist-packages') else []
    prefixes.append(Path(sys.prefix))
    if os.environ.get('AMENT_PREFIX_PATH'):
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix
        try:
            prefixes.append(Path(get_package_prefix(PACKAGE)))
        except PackageNotFoundError:
            pass
    return list(dict.fromkeys(prefixes))


def config_file(name: str) -> Path:
    """A file of the package's config/: the source tree's, else the installed share directory's."""
    places = [PACKAGE_ROOT / 'config', *(prefix / 'share' / PACKAGE / 'config' for prefix in install_prefixes())]
    for place in places:
        if (place / name).is_file():
            return place / name
    raise FileNotFoundError(f'{name}: not found in {", ".join(map(str, places))}; is {PACKAGE} installed '
                            '(or AMENT_PREFIX_PATH set to its prefix)?')


def node_executable(name: str) -> str:
    """The console script of a node: on PATH, beside the running interpreter (an unactivated venv), or in
    an install prefix's lib/gpmpc_ros (colcon's layout, setup.cfg)."""
    places = [Path(sys.executable).parent, *(prefix / 'lib' / PACKAGE for prefix in install_prefixes())]
    found = shutil.which(name, path=os.pathsep.join([os.environ.get('PATH', os.defpath), *map(str, places)]))
    if found is None:
        raise FileNotFoundError(f'{name}: console script not found on PATH nor in '
                                f'{", ".join(map(str, places))}; is {PACKAGE} installed?')
    return found


def node_environment(out: Path) -> dict[str, str]:
    """The environment of a run's node processes: this process's, unbuffered output, and rcl's log
    files in out/ros_log unless the user chose where they go (ROS_LOG_DIR, ROS_HOME)."""
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    if not (env.get('ROS_LOG_DIR') or env.get('ROS_HOME')):  # rcl's default is ~/.ros/log
        env['ROS_LOG_DIR'] = str(out / 'ros_log')
    return env


def write_params(path: Path, *, scenario: str, kind: str, real_time: bool,
                 overrides: dict[str, dict[str, object]] | None = None) -> Path:
    """config/sim.yaml with the scenario, controller kind, clock and `overrides` (node -> parameters) of this run."""
    params = load_yaml(config_file('sim.yaml'))
    # Lock-step runs refit inline (deterministic, replayable); real-time ones keep refits off the control path
    # and cut the iLQR iterations at a wall-time budget.
    # Real-time ones act on each feature at once, as on the robot, whose sensors do not share stamps.
    # A lock-step run's first frame waits for the recorder: one started 2 s of sim time late was seen
    # (its replay then began elsewhere and parted from the run at once).
    run_specific = {'sim_robot_node': {'lockstep': not real_time, 'wait_for_recorder': not real_time},
                    'gyro_node': {'report_calibration': not real_time},
                    'controller_node': {'kind': kind, 'gp_refit': 'background' if real_time else 'inline',
                                        'wait_for_stamps': not real_time,
                                        'solve_budget': REAL_TIME_SOLVE_BUDGET_S if real_time else 0.0,
                                        'cold_solve_budget': REAL_TIME_COLD_SOLVE_BUDGET_S if real_time else 0.0,
                                        'latency_budget': REAL_TIME_LATENCY_BUDGET_S if real_time else 0.0}}
    for overrides in (SCENARIOS[scenario], run_specific, overrides or {}):
        for node, values in overrides.items():
            params[node]['ros__parameters'].update(values)
    params['/**']['ros__parameters']['use_sim_time'] = not real_time
    params['sim_robot_node']['ros__parameters']['use_sim_time'] = False  # the sim is the clock
    path.write_text(yaml.safe_dump(params, sort_keys=False))
    return path


def add_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of `gpmpc loop`."""
    parser.add_argument('--scenario', choices=sorted(SCENARIOS), default='experiment')
    parser.add_argument('--kind', choices=('gpmpc', 'tmpc', 'qgpmpc'), default='gpmpc')
    parser.add_argument('--duration', type=float, default=60.0, metavar='S',
                        help='seconds of servoing from the first feature, simulated (lock-step) or wall '
                             '(--real-time); start-up may take up to 60 s more; default 60')
    parser.add_argument('--record', type=Path, metavar='BAG', help='record every topic, images included, here')
    parser.add_argument('--out', type=Path, default=Path('loop_out'), metavar='DIR',
                        help='figures, summary.json and node logs (default ./loop_out)')
    parser.add_argument('--real-time', action='store_true',
                        help='the sim on wall time instead of lock-step /clock (for latency figures)')
    parser.add_argument('--stop-when-reached', type=float, metavar='S',
                        help='stop S simulated seconds after the tolerance is first met')
    parser.add_argument('--domain-id', type=int,
                        help=f'ROS_DOMAIN_ID, 0..{MAX_DOMAIN_ID} (default: derived from the pid)')
    parser.add_argument('--record-only', default='', metavar='REGEX',
                        help='record only the topics this regular expression matches (default: all; '
                             f'{JUDGED_TOPICS!r} is what the judge reads)')


def own_domain(pid: int, shell_domain: str | None) -> int:
    """A loop's ROS_DOMAIN_ID from its pid, in 120..219, never the shell's own (`shell_domain`).

    The nodes are localhost-only, but on the shell's domain they would still meet whatever else this host runs
    there: a robot's nodes, or a second loop started by hand.
    """
    domain = 120 + pid % 100
    return 120 + (pid + 1) % 100 if shell_domain is not None and shell_domain.strip() == str(domain) else domain


@dataclass(frozen=True)
class NodeLaunch:
    """How one node's process starts: a command prefix (e.g. `ip netns exec NS`) and extra environment."""

    prefix: tuple[str, ...] = ()
    env: dict[str, str] = field(default_factory=dict)


class NodeProcesses:
    """The node processes of one run, each started by name from the run's parameter file; restartable."""

    def __init__(self, *, params: Path, out: Path, env: dict[str, str],
                 launch: dict[str, NodeLaunch] | None = None) -> None:
        """Args: params: parameter YAML; out: directory of the node logs; env: environment of every node."""
        self.params, self.out, self.env, self.launch = params, out, env, launch or {}
        self.running: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *, parameters: dict[str, object] | None = None) -> subprocess.Popen:
        """Start node `name` (log appended to out/NAME.log); `parameters` override the file's."""
        launch = self.launch.get(name, NodeLaunch())
        args = [*WITH_PARENT, *launch.prefix, node_executable(name), '--ros-args', '--params-file', str(self.params)]
        if parameters:  # a later file, as `-p` loses to the node's own section of the first
            extra = self.out / f'{name}.overrides.yaml'
            extra.write_text(yaml.safe_dump({name: {'ros__parameters': parameters}}))
            args += ['--params-file', str(extra)]
        with open(self.out / f'{name}.log', 'a') as log:
            self.running[name] = subprocess.Popen(args, env={**self.env, **launch.env}, stdout=log,
                                                  stderr=subprocess.STDOUT, start_new_session=True)
        return self.running[name]

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Send `sig` to node `name` and wait for it to exit; it no longer counts as running (nor as died)."""
        process = self.running.pop(name)
        process.send_signal(sig)
        try:
            process.wait(timeout=STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()

    def died(self) -> list[str]:
        """Nodes that exited on their own."""
        return [name for name, p in self.running.items() if p.poll() is not None]

    def death_report(self, name: str, *, lines: int = 8) -> str:
        """Exit code and the last `lines` of the log of node `name`, which has exited."""
        tail = (self.out / f'{name}.log').read_text(errors='replace').splitlines()[-lines:]
        return '\n'.join([f'{name} exited with code {self.running[name].returncode}; its log ends:',
                          *(f'    {line}' for line in tail)])

    def stop(self) -> None:
        """SIGINT every node still running, then terminate, then kill what is left."""
        _stop(self.running)


#: Called every supervision tick (0.1 s) with the processes and the recorder; returning True ends
#: the run. For fault injection (`gpmpc stress`).
LoopHook = Callable[[NodeProcesses, object], bool]


@dataclass
class LoopResult:
    """What one loop run produced; `stalled`: see `Ending`."""

    summary: dict
    bag: Path
    died: list[str] = field(default_factory=list)
    stalled: dict | None = None


@dataclass(frozen=True)
class Ending:
    """Why a run ended: `reason` ('duration', 'tolerance reached', 'hook', 'node died', 'stalled',
    'no feature', 'wall limit' or 'interrupted'), the nodes that exited on their own, and for a stall
    the node, its output topic, the servoing time it stopped at [s] and its process state."""

    reason: str
    died: list[str] = field(default_factory=list)
    stalled: dict | None = None


class Interruption:
    """While active (main thread only), the first SIGINT or SIGTERM raises KeyboardInterrupt, as Ctrl-C
    does; after it, or after `defer()`, signals are only noted, so that stopping the nodes, closing the
    bag and writing the summary run to the end.

    A second Ctrl-C raised inside the stop once left the bag deleted (an exception in `BagWriter`'s block)
    and the recorder's spinner thread inside rclpy at exit, which aborted (`terminate called without an
    active exception`).
    """

    def __init__(self) -> None:
        self.signal: str | None = None   # the first one's name
        self.at: datetime | None = None  # and when it came
        self.later = 0                   # signals after it
        self._deferring = False
        self._previous: dict[int, object] = {}

    def __enter__(self) -> Interruption:
        if threading.current_thread() is threading.main_thread():  # signal.signal works there only
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)

    def defer(self) -> None:
        """From now on a signal is only noted."""
        self._deferring = True

    def report(self, servo_s: float | None) -> dict | None:
        """summary.json's `interrupted`: None, or the signal, when (UTC), the servoing time reached [s]
        and how many signals came after it."""
        if self.signal is None:
            return None
        return {'signal': self.signal, 'at': self.at.isoformat(timespec='milliseconds'), 'servo_s': servo_s,
                'later_signals': self.later}

    def _handle(self, signum: int, frame: object) -> None:
        name = signal.Signals(signum).name
        if self.signal is None:
            self.signal, self.at = name, datetime.now(timezone.utc)
        else:
            self.later += 1
        if not self._deferring:
            self._deferring = True
            raise KeyboardInterrupt
        print(f'[loop] {name}: still stopping the nodes, closing the bag and writing the summary',
              file=sys.stderr, flush=True)


def run_loop(*, scenario: str = 'experiment', kind: str = 'gpmpc', duration_s: float = 60.0,
             record: Path | None = None, out: Path, real_time: bool = False,
             stop_when_reached_s: float | None = None, domain_id: int | None = None,
             progress: bool = True, overrides: dict[str, dict[str, object]] | None = None,
             env: dict[str, str] | None = None, launch: dict[str, NodeLaunch] | None = None,
             hook: LoopHook | None = None, record_only: str = '') -> LoopResult:
    """Start the four nodes, record, stop them, and judge the run (see module docstring).

    Args:
        record: bag to write with images; None records everything but images to out/loop_bag.
        duration_s: simulated (lock-step) or wall (real-time) seconds of servoing.
        stop_when_reached_s: end early this long after the tolerance is first met.
        overrides: node -> parameters on top of the scenario's.
        env: DDS environment on top of the defaults (e.g. ROS_AUTOMATIC_DISCOVERY_RANGE), nodes and recorder.
        launch: node -> how its process starts (command prefix, environment).
        hook: see `LoopHook`.
        record_only: regular expression: record only the topics it matches ('' = all), e.g. JUDGED_TOPICS.

    summary.json says why the run ended (`ended`, see `Ending`), `requested_duration_s`, `stalled` and
    `interrupted` (`Interruption.report`).

    Raises:
        KeyboardInterrupt: after SIGINT or SIGTERM, once the nodes are stopped and the bag (kept as
            recorded), figures and summary (marked `interrupted`) are written.
    """
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from gpmpc_ros.core.controller import node_config
    from gpmpc_ros.io.config import node_parameters
    from gpmpc_ros.nodes.recorder import Recorder

    check_option('duration_s', duration_s, above=0)
    if stop_when_reached_s is not None:
        check_option('stop_when_reached_s', stop_when_reached_s, at_least=0)
    if domain_id is not None:
        check_option('domain_id', domain_id, at_least=0, at_most=MAX_DOMAIN_ID)
    check_record_only('record_only', record_only)
    if record is not None:
        if record.exists():
            raise ValueError(f'{record}: exists already; record to a new path')
        output_directory(record.parent)
    output_directory(out)
    bag = record if record is not None else out / 'loop_bag'
    if record is None and bag.exists():
        shutil.rmtree(bag)
    domain = domain_id if domain_id is not None else own_domain(os.getpid(), os.environ.get('ROS_DOMAIN_ID'))
    dds = {'ROS_DOMAIN_ID': str(domain), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'FASTRTPS_DEFAULT_PROFILES_FILE': str(config_file('fastdds_loop.xml')), **(env or {})}
    os.environ.update(dds)  # the in-process recorder too
    if record_only:  # the sim's wait for a recorder counts its readers of topics this one may leave out
        sim = {'wait_for_recorder': False, **(overrides or {}).get('sim_robot_node', {})}
        overrides = {**(overrides or {}), 'sim_robot_node': sim}
    params = write_params(out / 'params.yaml', scenario=scenario, kind=kind, real_time=real_time,
                          overrides=overrides)
    for name in NODES:
        (out / f'{name}.log').unlink(missing_ok=True)
    shutil.rmtree(out / 'ros_log', ignore_errors=True)  # rcl's log files of an earlier run (node_environment)
    node_env = node_environment(out)
    if 'ROS_LOG_DIR' in node_env:  # the in-process recorder's rcl log too
        os.environ['ROS_LOG_DIR'] = node_env['ROS_LOG_DIR']
    nodes = NodeProcesses(params=params, out=out, env=node_env, launch=launch)
    config = node_config(node_parameters(params, 'controller_node'))  # the target and box it judges by
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    ending = Ending('interrupted')
    with Interruption() as interruption:
        try:
            with BagWriter(bag, keep_partial=True) as writer:
                # Lock-step: the sim waits for each frame's command to be written (wait_for_recorder), so a
                # recorder that falls behind slows the run; beside two busy loops it had lost ~10 % of every
                # topic once the loop, at rest, ran at ~130 frames/s.
                recorder = Recorder(writer, include=record_only, exclude='' if record is not None else IMAGE_TOPICS,
                                    acknowledge='' if real_time else COMMAND, context=context)
                executor = SingleThreadedExecutor(context=context)
                executor.add_node(recorder)
                spinner = threading.Thread(target=executor.spin, daemon=True)
                spinner.start()
                try:
                    for name in NODES[1:]:
                        nodes.start(name)
                    _wait_for_outputs(nodes, recorder)
                    nodes.start(NODES[0])
                    ending = _supervise(nodes, recorder, config, duration_s=duration_s, real_time=real_time,
                                        stop_when_reached_s=stop_when_reached_s, progress=progress, hook=hook)
                except BaseException as exc:  # Ctrl-C, SIGTERM: end the run here, keep its bag and summary
                    # Raised inside a C extension that calls back into Python (rclpy deserialising into a
                    # message's __init__), the KeyboardInterrupt arrives as the extension's error (pybind11's
                    # "Unable to convert function return value"): the signal, noted first, says what it was.
                    if not isinstance(exc, KeyboardInterrupt) and interruption.signal is None:
                        raise
                    print('[loop] interrupted: stopping the nodes', file=sys.stderr, flush=True)
                finally:
                    interruption.defer()
                    # Nodes first, so their last messages are recorded; the recorder before the bag closes.
                    try:
                        nodes.stop()
                    finally:
                        executor.shutdown(timeout_sec=1.0)
                        spinner.join(timeout=2.0)
                        recorder.destroy_node()
                for name in ending.died:
                    print(f'[loop] {nodes.death_report(name)}', file=sys.stderr, flush=True)
        finally:
            interruption.defer()
            nodes.stop()
            rclpy.try_shutdown(context=context)
        target = np.asarray(config.o_star)
        tolerance = np.asarray(config.goal_tolerance)
        box_min, box_max = np.asarray(config.box_min), np.asarray(config.box_max)
        run = load_run(bag)
        summary = summarise(run, target=target, tolerance=tolerance, box_min=box_min, box_max=box_max,
                            latency=real_time)
        lost = {topic: n for topic, n in recorder.lost.items() if n}
        if lost:
            print(f'[loop] the recording lost messages: {lost}', file=sys.stderr, flush=True)
        summary.update(scenario=scenario, kind=kind, clock='real time' if real_time else 'lock-step',
                       bag=str(bag), requested_duration_s=duration_s, ended=ending.reason, nodes_died=ending.died,
                       stalled=ending.stalled, interrupted=interruption.report(summary.get('duration_s')),
                       recorder_lost=lost)
        plot_run(run, out, target=target, tolerance=tolerance, box_min=box_min, box_max=box_max,
                 title=f'{kind} {scenario} loop')
        write_json(out / 'summary.json', summary)
    if interruption.signal is not None:
        raise KeyboardInterrupt
    return LoopResult(summary=summary, bag=bag, died=ending.died, stalled=ending.stalled)


def check_record_only(name: str, pattern: str) -> None:
    """Raise ValueError naming `name` unless `pattern` ('' = all) is a regular expression that records
    the topics the loop follows and judges the run by."""
    try:
        re.compile(pattern)
    except re.error as exc:
        raise ValueError(f'{name}: {pattern!r} is not a regular expression ({exc})') from None
    missing = [topic for topic in (FEATURE, HEADING, COMMAND) if pattern and not re.search(pattern, topic)]
    if missing:
        raise ValueError(f'{name}: {pattern!r} must match {", ".join(missing)}: the loop follows and judges '
                         f'the run by them (e.g. {JUDGED_TOPICS!r})')


def _not_up(recorder, names: tuple[str, ...] = NODES) -> str:
    """Which of the nodes `names` have not come up, and what nothing publishes yet ('' when all have):
    nodes none of whose `NODE_OUTPUTS` that the recorder follows has a publisher.

    Under load on cold numba caches a node took over a minute to start; a missing feature was then
    put down to the tag.
    """
    late = {name: [t for t in NODE_OUTPUTS[name] if recorder.records(t)] for name in names}
    late = {name: topics for name, topics in late.items()
            if topics and not any(t in recorder.counts for t in topics)}
    return '; '.join(f'{name} has not come up (nothing publishes {", ".join(topics)} yet; see {name}.log)'
                     for name, topics in late.items())


def _wait_for_outputs(nodes: NodeProcesses, recorder) -> None:
    """Before the sim starts: until the recorder has subscribed to what the other nodes publish, and
    a little longer, so that they have matched each other's and the recorder's subscriptions.

    Messages sent before a subscription matched are lost to it (volatile QoS). Started together, the
    recorder once missed the first 80 commands of a lock-step run, and the controller the heading of
    a frame that replay then answered: 2 of 6 runs of a 4 s record-and-replay differed.
    """
    deadline = time.monotonic() + START_UP_LIMIT_S
    expected = {topic for topic in AWAITED_OUTPUTS if recorder.records(topic)}
    while not expected <= set(recorder.counts) and time.monotonic() < deadline and not nodes.died():
        time.sleep(0.05)
    late = _not_up(recorder, NODES[1:])
    if late and not nodes.died():
        print(f'[loop] after {START_UP_LIMIT_S:.0f} s of wall time: {late}: starting the sim anyway', file=sys.stderr,
              flush=True)
    time.sleep(MATCH_SETTLE_S)


def _process_state(process: subprocess.Popen) -> str:
    """A node process's state letter from /proc/PID/stat ('T': stopped, e.g. by SIGSTOP; '?' if unknown)."""
    try:
        return Path(f'/proc/{process.pid}/stat').read_text().rsplit(')', 1)[1].split()[0]
    except (OSError, IndexError):
        return '?'


class StallWatch:
    """Lock-step: the node that stopped the frames, once a node's per-frame output (`FRAME_OUTPUTS`) has
    not advanced for `STALL_S` of wall time.

    A stopped process is named first. Otherwise it is the first node, in the frames' order, of those not
    advancing whose output is behind the newest frame; when none is behind, no new frame came: the sim.
    (The sim steps on after its lockstep_timeout without a command, so the other nodes may still advance.)
    """

    def __init__(self) -> None:
        self._seen: dict[str, tuple[int, float]] = {}  # node -> (stamp [ns], wall time it was first seen)

    def check(self, nodes: NodeProcesses, recorder, now: float, first_stamp: float) -> dict | None:
        """None, or what `Ending.stalled` holds: node, topic, servo_s (its last output's servoing time [s]),
        process_state."""
        stamps = {}
        for node, topic in FRAME_OUTPUTS.items():
            if topic in recorder.latest:
                sec, nanosec = header_stamp(recorder.latest[topic][1])
                stamps[node] = sec * NS_PER_S + nanosec
        for node, stamp in stamps.items():
            if self._seen.get(node, (None,))[0] != stamp:
                self._seen[node] = (stamp, now)
        idle = [node for node in stamps if now - self._seen[node][1] >= STALL_S]
        if not idle:
            return None
        states = {node: _process_state(p) for node, p in nodes.running.items()}
        newest = max(stamps.values())
        culprit = next((n for n in FRAME_OUTPUTS if states.get(n) == 'T'),
                       next((n for n in FRAME_OUTPUTS if n in idle and stamps[n] < newest), 'sim_robot_node'))
        state = states.get(culprit, '?')
        return {'node': culprit, 'topic': FRAME_OUTPUTS[culprit],
                'servo_s': round(stamps.get(culprit, newest) / NS_PER_S - first_stamp, 3),
                'process_state': 'stopped' if state == 'T' else state}


def stall_text(stalled: dict) -> str:
    """One line on a stall (`Ending.stalled`)."""
    state = ('its process is stopped (SIGSTOP?)' if stalled['process_state'] == 'stopped'
             else f'process state {stalled["process_state"]}: hung, waiting on its input, or the tag out of view')
    return (f'{stalled["node"]} stalled: {stalled["topic"]} has not advanced for {STALL_S:.0f} s of wall time, '
            f'since t={stalled["servo_s"]:.2f} s; {state}')


def _supervise(nodes: NodeProcesses, recorder, config, *, duration_s: float, real_time: bool,
               stop_when_reached_s: float | None, progress: bool, hook: LoopHook | None) -> Ending:
    """Wait for the duration, printing progress; returns why the run ended."""
    from rclpy.serialization import deserialize_message
    from geometry_msgs.msg import PointStamped, Vector3Stamped

    start_wall = time.monotonic()
    first_stamp: float | None = None
    reached_at: float | None = None
    last_print = 0.0
    # Servoing time counts from the first feature, so a slow start-up (imports, numba caches loading,
    # the controller's warm-up) never eats into it; lock-step time can also stall on a dead
    # controller. Never wait more than this in wall time.
    wall_limit = duration_s + START_UP_LIMIT_S if real_time else max(60.0, 20.0 * duration_s)
    # Real time: a cut or killed input (`gpmpc stress`) stops the outputs for a while on purpose.
    stalls = None if real_time else StallWatch()
    while True:
        time.sleep(0.1)
        died = nodes.died()
        if died:
            return Ending('node died', died=died)
        if hook is not None and hook(nodes, recorder):
            return Ending('hook')
        feature, heading = recorder.latest.get('/gpmpc/feature'), recorder.latest.get('/gpmpc/heading')
        elapsed = time.monotonic() - start_wall
        if feature is not None:
            f = deserialize_message(feature[1], PointStamped)
            t = f.header.stamp.sec + 1e-9 * f.header.stamp.nanosec
            first_stamp = t if first_stamp is None else first_stamp
            h = deserialize_message(heading[1], Vector3Stamped) if heading else None
            o = np.array([f.point.x, f.point.y, h.vector.z if h else math.nan])
            e = o - np.asarray(config.o_star[:3])
            # The recorder takes each topic on its own reader: the latest heading can be another frame's,
            # and near the target x_i and θ trade off, so a mixed pair looked in tolerance (a lock-step run
            # stopped at 34 s, out of tolerance, with the two of one frame never inside).
            same_frame = h is not None and h.header.stamp == f.header.stamp
            if reached_at is None and same_frame and config.goal_reached(np.concatenate([o, [0.0, 0.0]])):
                reached_at = t
            if progress and elapsed - last_print >= 2.0:
                last_print = elapsed
                # NaN: no heading yet, or the gyro reporting its still period (report_calibration)
                state = (f'θ={o[2]:+.4f}  |e|=({abs(e[0]):.4f}, {abs(e[1]):.4f}, {abs(e[2]):.4f})'
                         if math.isfinite(o[2]) else 'θ: waiting for the gyro\'s first heading')
                print(f'[loop] t={t - first_stamp:6.2f} s  x={o[0]:+.4f} y={o[1]:+.4f} {state}'
                      f'{"  in tolerance" if reached_at is not None else ""}', flush=True)
            if t - first_stamp >= duration_s:
                return Ending('duration')
            if stop_when_reached_s is not None and reached_at is not None and t - reached_at >= stop_when_reached_s:
                return Ending('tolerance reached')
            stalled = None if stalls is None else stalls.check(nodes, recorder, time.monotonic(), first_stamp)
            if stalled is not None:
                print(f'[loop] {stall_text(stalled)}: ending the run', file=sys.stderr, flush=True)
                return Ending('stalled', stalled=stalled)
        elif elapsed > START_UP_LIMIT_S:
            late = _not_up(recorder)
            cause = (f'{late}: a slow start-up (cold numba caches on a loaded machine?) or a hang'
                     if late else 'is the tag in view of the start pose? (see perception_node.log)')
            print(f'[loop] no feature after {elapsed:.0f} s of wall time: {cause}', file=sys.stderr, flush=True)
            return Ending('no feature')
        elif progress and elapsed - last_print >= 2.0:
            last_print = elapsed
            print(f'[loop] waiting for the first feature ({elapsed:.0f} s)', flush=True)
        if elapsed > wall_limit:
            print(f'[loop] stopping after {elapsed:.0f} s of wall time', file=sys.stderr, flush=True)
            return Ending('wall limit')


def _stop(processes: dict[str, subprocess.Popen]) -> None:
    """SIGINT every node still running, then terminate, then kill what is left."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        running = [p for p in processes.values() if p.poll() is None]
        if not running:
            return
        for p in running:
            p.send_signal(sig)
            if sig == signal.SIGINT:  # a stopped (SIGSTOP) node handles it only once continued
                p.send_signal(signal.SIGCONT)
        deadline = time.monotonic() + STOP_GRACE_S
        for p in running:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass


def last_diagnostics(bag: Path) -> dict[str, str]:
    """Key-values of the controller's last /diagnostics message in a bag (empty if there is none)."""
    from gpmpc_ros.nodes.controller_node import DIAGNOSTICS_NAME

    values: dict[str, str] = {}
    for m in read_messages(bag, topics=[DIAGNOSTICS]):
        for status in m.msg.status:
            if status.name == DIAGNOSTICS_NAME:
                values = {kv.key: kv.value for kv in status.values}
    return values


def measure_image_to_twist(*, duration_s: float = 20.0, kind: str = 'gpmpc') -> dict[str, dict]:
    """Image stamp → Twist latency [ms] (p50, p95, p99, max, n) of the real-time sim loop, two ways.

    `at_publish`: measured by controller_node right after it publishes `cmd_vel` (its clock minus
    the image stamp, the last 10 000 commands): rendering, DDS, perception, the controller step.
    `at_publish_servoing`: the same for the commands a solve made, i.e. while servoing (the rest are
    zero commands at the target, with no solve between image and command).
    `at_recorder`: the recorder's receipt of `gpmpc/command`, i.e. one DDS hop more.
    `run`: whether that loop converged, when it reached the tolerance, and its box violations, so
    that a latency is never read apart from the control it bought.
    """
    with tempfile.TemporaryDirectory(prefix='gpmpc_latency_') as tmp:
        # Only what is judged and measured: recording every topic, in this Python process, took ~30 % of
        # a core beside the nodes (more than any of them) and moved the p99 (46-64 ms against 32-47).
        result = run_loop(kind=kind, duration_s=duration_s, out=Path(tmp), real_time=True, progress=False,
                          record_only=JUDGED_TOPICS)
        if result.died:
            raise RuntimeError(f'image_to_twist: node(s) died: {", ".join(result.died)}')
        diagnostics = last_diagnostics(result.bag)
    if 'image_to_twist_ms' not in result.summary:
        raise RuntimeError(f'image_to_twist: the real-time loop published no command in {duration_s:.0f} s '
                           f'(+{START_UP_LIMIT_S:.0f} s allowed for start-up)')
    def window(prefix: str) -> dict[str, float]:
        return {k[len(prefix):]: float(v) for k, v in diagnostics.items() if k.startswith(prefix)}

    return {'at_publish': window('image_to_twist_ms_'), 'at_publish_servoing': window('image_to_twist_servoing_ms_'),
            'at_recorder': result.summary['image_to_twist_ms'], 'step_ms_max': float(diagnostics.get('step_ms_max', 'nan')),
            'run': {key: result.summary.get(key) for key in ('converged', 'time_to_tolerance_s', 'box_violations')}}


def measure_deadlines(*, duration_s: float = 40.0, deadline_s: float = 0.025, fallback: str = 'tmpc',
                      load_processes: int = 0, kind: str = 'gpmpc') -> dict[str, float | int]:
    """Deadline misses and fallbacks per 1000 controller steps in the real-time sim loop.

    Args:
        duration_s: wall seconds of servoing (30 steps per second).
        deadline_s: controller_node `deadline`; fallback: its `deadline_fallback` (tmpc | zero).
        load_processes: busy-loop Python processes started beside the loop (and stopped after it).

    Counters are the controller's last diagnostics (published every 0.5 s here).
    """
    load = [subprocess.Popen([sys.executable, '-c', 'while True: pass']) for _ in range(load_processes)]
    try:
        with tempfile.TemporaryDirectory(prefix='gpmpc_deadlines_') as tmp:
            overrides = {'controller_node': {'deadline': deadline_s, 'deadline_fallback': fallback,
                                             'diagnostics_period': 0.5}}
            result = run_loop(kind=kind, duration_s=duration_s, out=Path(tmp), real_time=True, progress=False,
                              overrides=overrides)
            if result.died:
                raise RuntimeError(f'deadlines: node(s) died: {", ".join(result.died)}')
            d = last_diagnostics(result.bag)
    finally:
        for p in load:
            p.kill()
            p.wait()
    steps, misses, fallbacks = (int(d.get(k, 0)) for k in ('steps', 'deadline_misses', 'deadline_fallbacks'))
    per_1000 = 1000.0 / steps if steps else math.nan
    return {'steps': steps, 'deadline_ms': 1e3 * deadline_s, 'load_processes': load_processes,
            'misses_per_1000': misses * per_1000, 'fallbacks_per_1000': fallbacks * per_1000,
            'step_ms_max': float(d.get('step_ms_max', 'nan')), 'load_average_1min': os.getloadavg()[0]}


def run(args: argparse.Namespace) -> int:
    """`gpmpc loop`: 0 when the run converged inside the box, 1 if not, 3 if a node died, 4 if one stalled.

    SIGTERM ends the run as Ctrl-C does: nodes stopped, bag and summary (marked interrupted) kept, and
    the KeyboardInterrupt makes the exit 130.
    """
    check_option('--duration', args.duration, above=0)
    if args.stop_when_reached is not None:
        check_option('--stop-when-reached', args.stop_when_reached, at_least=0)
    if args.domain_id is not None:
        check_option('--domain-id', args.domain_id, at_least=0, at_most=MAX_DOMAIN_ID)
    check_record_only('--record-only', args.record_only)
    stop_on_sigterm()
    result = run_loop(scenario=args.scenario, kind=args.kind, duration_s=args.duration, record=args.record,
                      out=args.out, real_time=args.real_time, stop_when_reached_s=args.stop_when_reached,
                      domain_id=args.domain_id, record_only=args.record_only)
    s = result.summary
    print(json_text(s))
    if result.died:
        print(f'gpmpc loop: node(s) died: {", ".join(result.died)} (logs in {args.out})', file=sys.stderr)
        return 3
    if result.stalled:
        print(f'gpmpc loop: {stall_text(result.stalled)} (logs in {args.out})', file=sys.stderr)
        return 4
    return 0 if s.get('converged') else 1
