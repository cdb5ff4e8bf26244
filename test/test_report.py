"""A loop's run read back from its bag (`gpmpc_ros.io.runs`, `gpmpc_ros.analysis.run_summary`): a frame counts once, and no heading is made
up before the gyro's first (not in the state, the summary or errors.png)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gpmpc_ros.io.bags import TYPESTORE, BagWriter
from gpmpc_ros.analysis.run_summary import plot_run, summarise
from gpmpc_ros.io.runs import COMMAND, FEATURE, HEADING, load_run
from figure_helpers import saved_figures

TARGET = np.array([-0.15, 0.2, 0.0, 0.0, 0.0])
BOX = dict(target=TARGET, tolerance=np.array([0.01, 0.01, 0.035]), box_min=np.array([-0.38, 0.0]),
           box_max=np.array([0.58, 0.26]))
FRAME_S = 0.1


def _header(t_s: float):
    types = TYPESTORE.types
    ns = int(round(t_s * 1e9))
    return types['std_msgs/msg/Header'](stamp=types['builtin_interfaces/msg/Time'](sec=ns // 10**9,
                                                                                   nanosec=ns % 10**9),
                                        frame_id='')


def _write_bag(path: Path, *, frames: list[float], headings: list[float], theta: float = 0.0) -> Path:
    """A bag of features at TARGET (stamps `frames` [s], in this order), headings `theta` at `headings` and a
    command per frame."""
    types = TYPESTORE.types
    vec = types['geometry_msgs/msg/Vector3']
    with BagWriter(path) as writer:
        for i, t in enumerate(sorted(set(frames) | set(headings))):
            rx = int(1e9 * t) + 1000 * i
            if t in headings:
                writer.write(HEADING, 'geometry_msgs/msg/Vector3Stamped', rx, types['geometry_msgs/msg/Vector3Stamped'](
                    header=_header(t), vector=vec(x=0.0, y=0.0, z=theta)))
            for k, frame_t in enumerate(frames):
                if frame_t == t:
                    point = types['geometry_msgs/msg/Point'](x=TARGET[0] + 1e-5 * k, y=TARGET[1], z=0.0)
                    writer.write(FEATURE, 'geometry_msgs/msg/PointStamped', rx + 1 + k,
                                 types['geometry_msgs/msg/PointStamped'](header=_header(t), point=point))
            if t in frames:
                twist = types['geometry_msgs/msg/Twist'](linear=vec(x=0.0, y=0.0, z=0.0),
                                                         angular=vec(x=0.0, y=0.0, z=0.0))
                writer.write(COMMAND, 'geometry_msgs/msg/TwistStamped', rx + 100,
                             types['geometry_msgs/msg/TwistStamped'](header=_header(t), twist=twist))
    return path


@pytest.mark.parametrize('resent', [[], [3], [3, 3, 7]])
def test_a_resent_frame_counts_once_as_first_perceived(tmp_path: Path, resent: list[int]) -> None:
    """Before, a lock-step loop's 13 resends (skipped by the controller) made `samples` 618 for 605 frames."""
    frames = [FRAME_S * k for k in range(10)]
    stamps = sorted(frames + [frames[k] for k in resent])
    run = load_run(_write_bag(tmp_path / 'bag', frames=stamps, headings=frames))
    np.testing.assert_allclose(run.feature_t, frames)
    first = [stamps.index(t) for t in frames]    # the bag's k-th feature has x_i TARGET + 1e-5 k
    np.testing.assert_allclose(run.feature[:, 0], TARGET[0] + 1e-5 * np.array(first))
    summary = summarise(run, latency=False, **BOX)
    assert summary['samples'] == 10 and summary['commands'] == 10


@pytest.mark.parametrize('first_heading, time_to_tolerance', [(0, 0.0), (4, 0.4), (None, None)],
                         ids=['from the first frame', 'from frame 4', 'never'])
def test_no_heading_is_made_up_before_the_first(tmp_path: Path, monkeypatch, first_heading: int | None,
                                                time_to_tolerance: float | None) -> None:
    """Before, the first heading was held back over the gyro's calibration: θ drawn and judged where it was
    never measured (a flat −0.52 rad over a loop's first 0.57 s)."""
    frames = [FRAME_S * k for k in range(10)]
    headings = [] if first_heading is None else frames[first_heading:]
    run = load_run(_write_bag(tmp_path / 'bag', frames=frames, headings=headings))
    theta = run.state()[:, 2]
    unmeasured = 10 if first_heading is None else first_heading
    assert np.isnan(theta[:unmeasured]).all() and np.all(theta[unmeasured:] == 0.0)
    summary = summarise(run, latency=False, **BOX)
    assert summary['time_to_tolerance_s'] == pytest.approx(time_to_tolerance)
    errors = saved_figures(monkeypatch, lambda: plot_run(run, tmp_path / 'out', title='loop', **BOX))['errors.png']
    drawn = errors.axes[2].get_lines()[0].get_ydata()
    assert np.isnan(drawn[:unmeasured]).all() and np.all(drawn[unmeasured:] == 0.0)
