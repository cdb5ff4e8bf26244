"""gpmpc_ros: Gaussian-process cautious MPC for visual servoing of a mobile robot.

The algorithms live in ROS-free subpackages (`core`, `perception`, `analysis`, `io`); `nodes`
holds the thin rclpy shells and `commands` the `gpmpc` command line.
"""

import os
import sys
import warnings

# The controller's linear algebra is many small factorisations at camera rate: multi-threaded BLAS
# only adds contention (a 200x200 Cholesky took ~185 ms instead of 0.3 ms on a loaded 2-core
# machine). Set before numpy loads; an explicit user setting wins.
_BLAS_THREADS = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')
if 'numpy' in sys.modules and not any(v in os.environ for v in _BLAS_THREADS):
    # BLAS read its thread count when numpy loaded: too late to set it here. Threaded, it also
    # changes the last bits of the closed loop (two Table 1 starts of 18 ended elsewhere).
    warnings.warn('gpmpc_ros was imported after numpy, so BLAS runs its default number of threads: import '
                  'gpmpc_ros first, or set OPENBLAS_NUM_THREADS=1', RuntimeWarning, stacklevel=2)
for _var in _BLAS_THREADS:
    os.environ.setdefault(_var, '1')

__version__ = '0.1.0'
