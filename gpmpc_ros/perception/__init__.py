"""ROS-free perception: image buffers to arrays, AprilTag detection, normalised features, rendering."""
import cv2

# OpenCV splits each call over a thread per core. Beside the other nodes on a 2-core machine its
# helper thread often waits for a core, and the call waits for it: rendering and converting a frame
# took p99 7.9 ms with two threads, 3.7 ms with one (both cores busy, measured). Perception and the
# simulated camera are single-threaded by design (the detector has its own `nthreads`).
cv2.setNumThreads(0)
