"""ament_python package gpmpc_ros (colcon: executables in lib/gpmpc_ros for ros2 run); also installs with plain
pip, its console scripts then in bin/ (README, "On the robot")."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'gpmpc_ros'

setup(
    name=PACKAGE,
    version='0.1.0',
    license='Apache-2.0',
    description='Gaussian-process cautious MPC for visual servoing of a TurtleBot2 (ROS 2 Jazzy)',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', glob('config/*.yaml') + glob('config/*.xml')),
    ],
    python_requires='>=3.10',
    install_requires=[
        'numpy>=1.24',
        'scipy>=1.10',
        'numba>=0.58',
        'opencv-python-headless>=4.7',
        'pupil-apriltags>=1.0.4',
        'rosbags>=0.10',
        'matplotlib>=3.7',
        'PyYAML>=6',
    ],
    extras_require={
        'pypi-ros': [
            'ros-jazzy-rclpy==7.1.6',
            'ros-jazzy-common-interfaces==5.3.6',
            'ros-jazzy-rmw-fastrtps-cpp==8.4.3',
        ],
        'test': ['pytest>=7', 'hypothesis>=6'],
        'bench': ['casadi>=3.6'],
    },
    zip_safe=True,
    entry_points={
        'console_scripts': [
            'gpmpc = gpmpc_ros.cli:main',
            'perception_node = gpmpc_ros.nodes.perception_node:main',
            'gyro_node = gpmpc_ros.nodes.gyro_node:main',
            'controller_node = gpmpc_ros.nodes.controller_node:main',
            'sim_robot_node = gpmpc_ros.nodes.sim_robot_node:main',
        ],
    },
)
