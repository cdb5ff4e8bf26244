"""gpmpc_ros: Gaussian-process cautious MPC for visual servoing of a mobile robot.

The algorithms live in ROS-free subpackages (`core`, `perception`, `analysis`, `io`); `nodes`
holds the thin rclpy shells and `commands` the `gpmpc` command line.
"""

import os

# The controller's linear algebra is many small factorisations at camera rate: multi-threaded BLAS
# only adds contention (a 200x200 Cholesky took ~185 ms instead of 0.3 ms on a loaded 2-core
# machine). Set before numpy loads; an explicit user setting wins.
for _var in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

__version__ = '0.1.0'
