"""gpmpc replay: a bag of rendered frames, IMU and odometry gives the same commands twice."""
import math

import numpy as np
import pytest
import yaml

from gpmpc_ros.commands.loop import config_file
from gpmpc_ros.commands.replay import PREFIX, replay
from gpmpc_ros.core.plant import PlantConfig
from gpmpc_ros.io.bags import TYPESTORE, BagWriter
from gpmpc_ros.io.report import load_run
from gpmpc_ros.nodes.sim import SimRobot
from gpmpc_ros.perception.image import array_to_image

TOPICS = {'image': '/camera/color/image_raw', 'info': '/camera/color/camera_info', 'imu': '/imu', 'odom': '/odom'}
T = TYPESTORE.types


def _header(ns):
    return T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=ns // 10**9, nanosec=ns % 10**9),
                                    frame_id='camera')


def _write_bag(path, frames=45, *, disorder=False):
    """A bag as the sim would record it, with the robot creeping forward and turning.

    disorder: frame 10's image recorded twice (a lock-step resend), frame 20's IMU recorded after its image.
    """
    sim = SimRobot(PlantConfig.experiment(), np.array([0.5, 0.07, -math.pi / 6, 0, 0]), tag_size=0.16, tag_id=0,
                   intrinsics=(607.5, 606.2, 325.5, 243.8))
    info = sim.camera_info()
    with BagWriter(path) as writer:
        for k in range(frames):
            ns = 10**9 + k * 10**9 // 30
            h = _header(ns)
            vec = T['geometry_msgs/msg/Vector3']
            imu = T['sensor_msgs/msg/Imu'](
                header=h, orientation=T['geometry_msgs/msg/Quaternion'](x=0., y=0., z=0., w=1.),
                orientation_covariance=np.zeros(9), angular_velocity=vec(x=0., y=0., z=sim.plant.imu_rate()),
                angular_velocity_covariance=np.zeros(9), linear_acceleration=vec(x=0., y=0., z=0.),
                linear_acceleration_covariance=np.zeros(9))
            writer.write(TOPICS['imu'], 'sensor_msgs/msg/Imu', ns + (3 if disorder and k == 20 else 0), imu)
            fields = array_to_image(sim.image())
            fields['data'] = np.frombuffer(fields['data'], dtype=np.uint8)
            writer.write(TOPICS['info'], 'sensor_msgs/msg/CameraInfo', ns + 1, T['sensor_msgs/msg/CameraInfo'](
                header=h, height=info['height'], width=info['width'], distortion_model=info['distortion_model'],
                d=np.array(info['d']), k=np.array(info['k']), r=np.array(info['r']), p=np.array(info['p']),
                binning_x=0, binning_y=0, roi=T['sensor_msgs/msg/RegionOfInterest'](
                    x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)))
            image = T['sensor_msgs/msg/Image'](header=h, **fields)
            writer.write(TOPICS['image'], 'sensor_msgs/msg/Image', ns + 2, image)
            if disorder and k == 10:
                writer.write(TOPICS['image'], 'sensor_msgs/msg/Image', ns + 4, image)
            sim.step(np.array([0.1, 0.1]), 1 / 30)
    return path


@pytest.mark.parametrize('solve_ahead', [False, True])
def test_replay_twice_gives_identical_commands(tmp_path, solve_ahead):
    bag = _write_bag(tmp_path / 'in')
    values = yaml.safe_load(config_file('sim.yaml').read_text())
    values['controller_node']['ros__parameters']['solve_ahead'] = solve_ahead
    params = tmp_path / 'params.yaml'
    params.write_text(yaml.safe_dump(values))
    runs = []
    for i in range(2):
        counts = replay(bag, tmp_path / f'out{i}', params=params, topics=TOPICS)
        assert counts['features'] == counts['images'] == 45
        runs.append(load_run(tmp_path / f'out{i}', prefix=PREFIX))
    assert runs[0].command.shape == (45, 2)
    np.testing.assert_array_equal(runs[0].command, runs[1].command)
    np.testing.assert_array_equal(runs[0].feature, runs[1].feature)


def test_replay_acts_on_a_resent_frame_once_and_in_stamp_order(tmp_path):
    """A resent image and an IMU sample recorded after its image change nothing."""
    params = config_file('sim.yaml')
    replay(_write_bag(tmp_path / 'clean'), tmp_path / 'out_clean', params=params, topics=TOPICS)
    counts = replay(_write_bag(tmp_path / 'disordered', disorder=True), tmp_path / 'out_disordered',
                    params=params, topics=TOPICS)
    assert counts['skipped'] == 1
    clean, disordered = (load_run(tmp_path / name, prefix=PREFIX) for name in ('out_clean', 'out_disordered'))
    np.testing.assert_array_equal(clean.command, disordered.command)
    np.testing.assert_array_equal(clean.heading, disordered.heading)
