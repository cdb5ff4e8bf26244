"""Items 2 and 3: input cuts and node kills in the real-time loop, and the stops they cause.

A hook of `gpmpc loop` runs a schedule of faults on wall time; afterwards the run's bag is read
and each fault judged by `gpmpc_ros.stress.metrics` (stamps and receive times share the system clock).
"""
from __future__ import annotations

import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gpmpc_ros.io.bags import read_messages
from gpmpc_ros.io.messages import NS_PER_S, stamp_to_ns
from gpmpc_ros.io.output import output_directory, write_json
from gpmpc_ros.stress import metrics
from gpmpc_ros.stress.probes import diagnostics, latest, progress, set_parameter

#: Stream muted in the sim -> the topic whose last message is the last good input.
CUT_TOPICS = {'camera': '/camera/color/camera_info', 'imu': '/imu', 'odom': '/odom'}
#: Node killed -> the topic whose last message is its last good output.
KILL_TOPICS = {'perception_node': '/gpmpc/feature', 'gyro_node': '/gpmpc/heading',
               'sim_robot_node': '/camera/color/camera_info'}
STOP_TARGET_S = 0.25       # [s] last good input -> zero Twist
STILL_V, STILL_W = 0.005, 0.01  # [m/s], [rad/s] ground-truth speeds below which the base has stopped
RESTART_LIMIT_S = 60.0     # [s wall] for a restarted node to bring commands back
#: [s wall] after which a restart that brought no command back is repeated, once. Fast DDS 2.14 can
#: leave a writer pushing into the shared-memory port of a reader killed by SIGKILL after the restarted
#: reader recreated it (eProsima/Fast-DDS#5469, fix #4728 not released): the new reader gets nothing.
RESTART_RETRY_S = 20.0
#: Topics whose newest receipt tells, for a restart that brought nothing back, which input is missing.
WATCHED_TOPICS = ('/camera/color/camera_info', '/gpmpc/feature', '/gpmpc/heading', '/odom', '/diagnostics',
                  '/cmd_vel')
NODES = ('perception_node', 'gyro_node', 'sim_robot_node', 'controller_node')


def _bag_series(bag: Path, topics: set[str]) -> dict[str, list]:
    """topic -> list of (receive time [s], message) from a run's bag."""
    out: dict[str, list] = {t: [] for t in topics}
    for m in read_messages(bag, topics=topics):
        out[m.topic].append((m.timestamp / NS_PER_S, m.msg))
    return out


def _stamps(rows: list) -> np.ndarray:
    return np.array([stamp_to_ns(msg.header.stamp) / NS_PER_S for _, msg in rows])


def _commands(rows: list) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([t for t, _ in rows]),
            np.array([[msg.linear.x, msg.angular.z] for _, msg in rows]).reshape(-1, 2))


def _wait_moving(recorder, since: float) -> bool:
    """Whether a non-zero /cmd_vel was received after `since` [s, system clock]."""
    from geometry_msgs.msg import Twist

    newest = recorder.latest.get('/cmd_vel')
    if newest is None or newest[0] / NS_PER_S <= since:
        return False
    msg = latest(recorder, '/cmd_vel', Twist)
    return abs(msg.linear.x) > metrics.ZERO_EPS or abs(msg.angular.z) > metrics.ZERO_EPS


def _received_since(recorder, since: float) -> dict[str, float | None]:
    """Per watched topic: seconds from `since` [s, system clock] to its newest receipt, None if none since."""
    out = {}
    for topic in WATCHED_TOPICS:
        newest = recorder.latest.get(topic)
        t = None if newest is None else newest[0] / NS_PER_S - since
        out[topic] = None if t is None or t <= 0.0 else round(t, 3)
    return out


def _armed(schedule, recorder, now: float) -> bool:
    """False until servoing has begun; then the schedule's first fault is due `settle_s` later.

    The first faults wait for servoing because a cold numba cache delays the first command.
    """
    if schedule._next is None:
        if _wait_moving(recorder, 0.0):
            schedule._next = now + schedule.settle_s
        return False
    return True


@dataclass
class CutSchedule:
    """`LoopHook`: `settle_s` after servoing began, mute each stream `cuts` times for `off_s`, `on_s` apart."""

    cuts: int
    off_s: float = 0.6
    on_s: float = 1.5
    settle_s: float = 2.0
    streams: tuple[str, ...] = tuple(CUT_TOPICS)
    events: list[dict] = field(default_factory=list)  # stream, cut_t, restore_t [s, system clock]
    _next: float | None = None

    @property
    def planned(self) -> int:
        """How many cuts the schedule makes."""
        return self.cuts * len(self.streams)

    @property
    def done(self) -> bool:
        """Whether every cut was made."""
        return len(self.events) == self.planned

    def __call__(self, nodes, recorder) -> bool:
        now = time.monotonic()
        if not _armed(self, recorder, now):
            return False
        if now < self._next:
            return False
        if self.done:
            return True
        i = len(self.events)
        stream = self.streams[i % len(self.streams)]
        event = {'stream': stream, 'cut_t': time.time()}
        set_parameter(recorder, 'sim_robot_node', 'mute', stream)
        time.sleep(self.off_s)
        event['restore_t'] = time.time()
        set_parameter(recorder, 'sim_robot_node', 'mute', '')
        self.events.append(event)
        self._next = time.monotonic() + self.on_s
        progress(f'cut {i + 1}/{self.planned}: {stream} muted {self.off_s} s')
        return False


def judge_cuts(bag: Path, events: list[dict], *, on_s: float) -> dict:
    """Stop latency of each cut (last input before the restore -> first zero /cmd_vel) and resumption."""
    series = _bag_series(bag, {'/cmd_vel', *CUT_TOPICS.values()})
    cmd_t, cmd = _commands(series['/cmd_vel'])
    cuts = []
    for e in events:
        r = metrics.stop_latency(input_t=_stamps(series[CUT_TOPICS[e['stream']]]), cut_t=e['restore_t'],
                                  cmd_t=cmd_t, cmd=cmd)
        r.update(e, resumed=metrics.resumed(cmd_t=cmd_t, cmd=cmd, start_t=e['restore_t'],
                                             end_t=e['restore_t'] + on_s))
        cuts.append(r)
    per_stream = {}
    for stream in CUT_TOPICS:
        valid = [c for c in cuts if c['stream'] == stream and c['moving']]
        lat = [c['latency_s'] for c in valid if c['latency_s'] is not None]
        per_stream[stream] = {**metrics.latency_stats(lat), 'cuts': sum(c['stream'] == stream for c in cuts),
                              'moving_at_cut': len(valid), 'never_stopped': len(valid) - len(lat),
                              'resumed': sum(c['resumed'] for c in valid)}
    all_lat = [c['latency_s'] for c in cuts if c['moving'] and c['latency_s'] is not None]
    return {'target_s': STOP_TARGET_S, 'per_stream': per_stream, 'all': metrics.latency_stats(all_lat),
            'meets_target': bool(all_lat) and max(all_lat) <= STOP_TARGET_S, 'cuts': cuts}


def plot_cuts(cuts: list[dict], path: Path, *, timeout_s: float) -> None:
    """Stop latency of every cut of a moving robot, per stream, against the target."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for i, stream in enumerate(CUT_TOPICS):
        lat = [c['latency_s'] for c in cuts if c['stream'] == stream and c['moving'] and c['latency_s'] is not None]
        ax.scatter(np.full(len(lat), i) + np.linspace(-0.2, 0.2, len(lat)), lat, s=12, label=f'{stream} (n = {len(lat)})')
    ax.axhline(STOP_TARGET_S, color='r', ls='--', lw=1, label=f'target {STOP_TARGET_S} s')
    ax.axhline(timeout_s, color='grey', ls=':', lw=1, label=f'controller timeout {timeout_s} s')
    ax.set_xticks(range(len(CUT_TOPICS)), list(CUT_TOPICS))
    ax.set_ylabel('last good input -> zero Twist [s]')
    ax.set_title('input cuts in the real-time loop')
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@dataclass
class KillSchedule:
    """`LoopHook`: SIGKILL each node in turn and restart it once `dead_s` has passed, then the
    controller's GP checks (graceful restarts with and without `gp_file`), then wait for convergence.

    A restarted gyro starts from the last published heading and a restarted sim from the last true
    state at rest (what a supervisor persisting them would do); the controller from `gp_file` or fresh.
    """

    gp_file: Path
    config: object  # ControllerConfig, for goal_reached
    kills: tuple[str, ...] = NODES
    dead_s: float = 2.0
    settle_s: float = 4.0
    converge_limit_s: float = 120.0  # [s wall] after the last fault for the tolerance to be met
    gp_checks: bool = True  # restart the controller with and without gp_file (T-MPC has no GP to keep)
    events: list[dict] = field(default_factory=list)
    _plan: list[tuple] = field(default_factory=list)
    _next: float | None = None
    _pending: dict | None = None
    _tasks_stopped: bool = False

    def __post_init__(self) -> None:
        self._plan = [('kill', name) for name in self.kills]
        if self.gp_checks:
            self._plan += [('gp', str(self.gp_file)), ('gp', '')]  # survives when asked; fresh otherwise

    @property
    def done(self) -> bool:
        """Whether every kill and GP check was made and its restart judged."""
        return not self._plan and self._pending is None

    def __call__(self, nodes, recorder) -> bool:
        now = time.monotonic()
        if not _armed(self, recorder, now):
            return False
        if self._pending is not None:  # a restarted node: wait for commands to flow again
            e = self._pending
            if 'gp_size_after' in e and e['gp_size_after'] is None:
                d = recorder.latest.get('/diagnostics')
                values = diagnostics(recorder)
                if d is not None and d[0] / NS_PER_S > e['restart_t'] and int(values['steps']) > 0:
                    e['gp_size_after'] = int(values['gp_size'])  # after its first step: loaded + 1, or fresh
            since = time.time() - e['restart_t']
            if _wait_moving(recorder, e['restart_t']) and e.get('gp_size_after', 0) is not None:
                e['resumed_after_s'] = since
                self._pending, self._next = None, now + self.settle_s
            elif since > RESTART_LIMIT_S:
                e['resumed_after_s'] = None
                self._pending, self._next = None, now + self.settle_s
            elif since > RESTART_RETRY_S and 'retry' not in e:
                self._retry(nodes, recorder, e)
            return False
        if now < self._next:
            return False
        if not self._plan:
            if not self._tasks_stopped:  # judge the recovery, not the next task's start
                self._tasks_stopped = True
                try:
                    set_parameter(recorder, 'sim_robot_node', 'task_period', 0.0)
                    progress('faults done: no more tasks; waiting for the tolerance')
                except RuntimeError as exc:  # only the convergence verdict depends on it
                    progress(f'faults done; tasks go on ({exc}); waiting for the tolerance')
            return self._converged(recorder) or now - self._next > self.converge_limit_s
        action, arg = self._plan.pop(0)
        if action == 'kill':
            self._kill_restart(nodes, recorder, arg)
        else:
            self._gp_restart(nodes, recorder, arg)
        return False

    def _retry(self, nodes, recorder, e: dict) -> None:
        """Restart the node of event `e` again, as a supervisor's liveness check would, noting what was missing."""
        e['retry'] = {'t': time.time(), 'received': _received_since(recorder, e['restart_t'])}
        progress(f"no command {RESTART_RETRY_S:g} s after restarting {e['node']} (received since: "
                 f"{e['retry']['received']}); restarting it once more")
        nodes.kill(e['node'], signal.SIGINT)
        nodes.start(e['node'], parameters=e['parameters'])

    def _converged(self, recorder) -> bool:
        from geometry_msgs.msg import PointStamped, Vector3Stamped

        f, h = latest(recorder, '/gpmpc/feature', PointStamped), latest(recorder, '/gpmpc/heading', Vector3Stamped)
        reached = f is not None and h is not None and \
            self.config.goal_reached(np.array([f.point.x, f.point.y, h.vector.z, 0.0, 0.0]))
        if reached and not any(e.get('converged_t') for e in self.events):
            self.events.append({'node': 'all', 'converged_t': time.time()})
            progress('converged after the faults')
        return reached

    def _restart_parameters(self, recorder, name: str) -> dict[str, object]:
        from geometry_msgs.msg import PointStamped, Vector3Stamped
        from nav_msgs.msg import Odometry

        if name == 'gyro_node':
            return {'initial_heading': latest(recorder, '/gpmpc/heading', Vector3Stamped).vector.z}
        if name == 'sim_robot_node':
            f = latest(recorder, '/sim/true_feature', PointStamped)
            q = latest(recorder, '/sim/ground_truth', Odometry).pose.pose.orientation
            return {'initial_state': [f.point.x, f.point.y, 2.0 * float(np.arctan2(q.z, q.w)), 0.0, 0.0]}
        return {}

    def _kill_restart(self, nodes, recorder, name: str) -> None:
        kill_t = time.time()
        nodes.kill(name, signal.SIGKILL)
        progress(f'SIGKILL {name}; restart in {self.dead_s} s')
        time.sleep(self.dead_s)
        parameters = self._restart_parameters(recorder, name)
        event = {'node': name, 'signal': 'SIGKILL', 'kill_t': kill_t, 'restart_t': time.time(),
                 'parameters': parameters}
        nodes.start(name, parameters=parameters)
        self.events.append(event)
        self._pending = event

    def _gp_restart(self, nodes, recorder, gp_file: str) -> None:
        before = int(diagnostics(recorder).get('gp_size', 0))
        kill_t = time.time()
        nodes.kill('controller_node', signal.SIGINT)  # graceful: saves the GP to the gp_file it started with
        progress(f'SIGINT controller_node (gp_size {before}); restart with gp_file={gp_file!r}')
        event = {'node': 'controller_node', 'signal': 'SIGINT', 'kill_t': kill_t, 'restart_t': time.time(),
                 'parameters': {'gp_file': gp_file}, 'gp_file': gp_file, 'gp_size_before': before,
                 'gp_size_after': None}
        nodes.start('controller_node', parameters=event['parameters'])
        self.events.append(event)
        self._pending = event


def judge_kills(bag: Path, events: list[dict]) -> dict:
    """Per kill: stop latency (last output of the dead node -> zero /cmd_vel) or, for the controller,
    the time from its last command until the ground truth is still; whether commands resumed; GP sizes."""
    series = _bag_series(bag, {'/cmd_vel', '/sim/ground_truth', *KILL_TOPICS.values()})
    cmd_t, cmd = _commands(series['/cmd_vel'])
    truth_t = np.array([t for t, _ in series['/sim/ground_truth']])
    speed = np.array([max(abs(m.twist.twist.linear.x) / STILL_V, abs(m.twist.twist.angular.z) / STILL_W)
                      for _, m in series['/sim/ground_truth']])  # > 1: moving
    kills = []
    for e in (e for e in events if e.get('signal')):
        r = dict(e)
        if e['node'] in KILL_TOPICS:
            r.update(metrics.stop_latency(input_t=_stamps(series[KILL_TOPICS[e['node']]]), cut_t=e['restart_t'],
                                           cmd_t=cmd_t, cmd=cmd))
            r['within_target'] = r['latency_s'] is not None and r['latency_s'] <= STOP_TARGET_S
        elif e['signal'] == 'SIGKILL':
            last_cmd = float(cmd_t[cmd_t < e['restart_t']][-1])
            window = truth_t < e['restart_t']
            still = metrics.settle_time(t=truth_t[window], speed=speed[window], start_t=last_cmd, threshold=1.0)
            r.update(last_cmd_t=last_cmd, still_after_s=None if still is None else still - last_cmd,
                     moving=bool(np.any(speed[(truth_t > last_cmd - 0.2) & (truth_t <= last_cmd)] >= 1.0)))
        kills.append(r)
    gp = {('kept' if e['gp_file'] else 'fresh'): {'before': e['gp_size_before'], 'after': e['gp_size_after']}
          for e in kills if 'gp_file' in e}
    return {'kills': kills, 'gp_size': gp, 'all_resumed': all(k.get('resumed_after_s') is not None for k in kills),
            'retried': [k['node'] for k in kills if 'retry' in k],
            'converged_after_faults': any(e.get('converged_t') for e in events)}


def timeout_range() -> tuple[float, float]:
    """[s] the controller's input timeout may be: its parameter's range."""
    from gpmpc_ros.io.parameters import controller_table

    spec = controller_table()['timeout']
    return spec.low, spec.high


def run_faults(*, out: Path, item: str, cuts: int = 20, timeout_s: float = 0.15, kind: str = 'gpmpc',
               kills: tuple[str, ...] = NODES, converge_limit_s: float = 120.0, domain_id: int | None = None) -> dict:
    """Item 'cuts' (2) or 'kills' (3) in the real-time loop; writes out/ITEM.json and returns it.

    cuts: per stream; timeout_s: the controller's input timeout [s] (`timeout_range`; stock: 0.25 s, which
    alone exceeds the 0.25 s target); kills, converge_limit_s: see KillSchedule; domain_id: see `run_loop`.
    The report's `complete` says whether every fault was made, `nodes_died` which nodes exited on their own.

    Raises:
        KeyboardInterrupt: on SIGINT or SIGTERM (see `run_loop`), with no ITEM.json or figure written.
    """
    from gpmpc_ros.cli import check_option
    from gpmpc_ros.commands.loop import run_loop
    from gpmpc_ros.core.controller import ControllerConfig

    if item not in ('cuts', 'kills'):
        raise ValueError(f"item: must be 'cuts' or 'kills', got {item!r}")
    if item == 'cuts' and cuts < 1:  # the schedule ends after cuts x streams cuts: never, below 1
        raise ValueError(f'cuts: must be >= 1, got {cuts}')
    low, high = timeout_range()
    check_option('timeout_s', timeout_s, at_least=low, at_most=high)
    output_directory(out)
    for stale in (f'{item}.json', f'{item}.png'):  # an earlier run's: an interrupted one writes neither
        (out / stale).unlink(missing_ok=True)
    loop_out = out / f'{item}_loop'
    controller = {'timeout': timeout_s, 'watchdog_period': 0.02}
    if item == 'cuts':
        hook = CutSchedule(cuts=cuts)
        overrides = {'controller_node': controller, 'sim_robot_node': {'task_period': 8.0}}  # keep it servoing
    else:
        hook = KillSchedule(gp_file=out / 'gp.npz', config=ControllerConfig.experiment(kind), kills=kills,
                            converge_limit_s=converge_limit_s, gp_checks=kind != 'tmpc')
        hook.gp_file.unlink(missing_ok=True)
        gp_file = {'gp_file': str(hook.gp_file)} if hook.gp_checks else {}
        overrides = {'controller_node': {**controller, **gp_file},
                     'sim_robot_node': {'task_period': 15.0}}  # still servoing when the controller goes
    result = run_loop(kind=kind, duration_s=1e5, out=loop_out, real_time=True, progress=False,
                      overrides=overrides, hook=hook, domain_id=domain_id)
    if item == 'cuts':
        report = {'controller_timeout_s': timeout_s, 'cuts_planned': hook.planned,
                  **judge_cuts(result.bag, hook.events, on_s=hook.on_s)}
        plot_cuts(report['cuts'], out / 'cuts.png', timeout_s=timeout_s)
    else:
        report = judge_kills(result.bag, hook.events)
    report.update(kind=kind, complete=hook.done, nodes_died=result.died, loop_dir=str(loop_out))
    write_json(out / f'{item}.json', report)
    return report
