# gpmpc_ros on a TurtleBot2 (kobuki_ros) with a RealSense D435 (realsense2_camera >= 4.55):
# the paper's experiment (DESIGN.md §4, Section 5 of the paper). Topic names are remapped on the
# command line (parameters files cannot remap):
#
#   ros2 run gpmpc_ros perception_node --ros-args --params-file config/turtlebot2.yaml \
#       -r camera/color/image_raw:=/camera/camera/color/image_raw \
#       -r camera/color/camera_info:=/camera/camera/color/camera_info
#   ros2 run gpmpc_ros gyro_node --ros-args --params-file config/turtlebot2.yaml -r imu:=/sensors/imu_data
#   ros2 run gpmpc_ros controller_node --ros-args --params-file config/turtlebot2.yaml \
#       -r cmd_vel:=/commands/velocity -r odom:=/odom
#
# kobuki_ros: subscribes commands/velocity (Twist, reliable, depth 10), publishes odom (50 Hz) and
# sensors/imu_data (angular_velocity.z); it stops the base 0.6 s after the last command.
/**:
  ros__parameters:
    y_c: 0.2                      # [m] measured height of the tag centre above the camera's optical axis

perception_node:
  ros__parameters:
    family: tag36h11
    tag_id: 0                     # id of the printed marker
    quad_decimate: 2.0            # ~6 ms per 640x480 frame at 30 fps
    nthreads: 1
    roi_margin: 0.5               # search 0.5 tag sizes around the last detection first (~1 ms); 0 = whole frame

gyro_node:
  ros__parameters:
    initial_heading: -0.5235987755982988   # [rad] the experiment starts at theta = -pi/6, target 0
    bias_duration: 2.0            # [s] keep the robot still this long after start: Kobuki gyro bias
    max_still_rate: 0.05          # [rad/s] largest |mean| and spread of the still period's rates (Kobuki bias
                                  #     ~0.01): a period beyond it (the robot moved) is refused, warned, restarted

controller_node:
  ros__parameters:
    scenario: experiment          # o* = [-0.15, 0.2, 0, 0, 0], Q = diag(0.1, 0.4, 0.05, 0, 0),
                                  # R = diag(0.003, 0.003), x in [-0.38, 0.58], y in [0, 0.26],
                                  # |v|, |w| <= 0.2, T = 1/30 s, tolerance (0.01, 0.01, 0.035 rad)
    kind: gpmpc
    # The experiment's cost, target and limits, written out to be tuned here (floats: 1.0, not 1).
    # Left out, each takes the scenario's value.
    Q: [0.1, 0.4, 0.05, 0.0, 0.0] # diag Q of (43) on [x_i, y_i, theta, v, w]
    R: [0.003, 0.003]             # diag R of (43) on [v, w]
    o_star: [-0.15, 0.2, 0.0, 0.0, 0.0]  # target [x_i, y_i, theta [rad], v [m/s], w [rad/s]]
    box_min: [-0.38, 0.0]         # visibility box (47) [x_i, y_i]: keep the tag's corners in the image
    box_max: [0.58, 0.26]         # the paper's; but its x_i = 0.58 is outside the D435 image (x_i <= cx/fx
                                  #     = 0.536): for a tag of side s choose x_max <= cx/fx - (s/2) y_max / y_c,
                                  #     e.g. 0.43 for s = 0.16 m, y_max = 0.26, y_c = 0.2 (README, Departures)
    b1: 100.0                     # upper / lower barrier weights (48)
    b2: 100.0
    quantile: 2.0                 # the barriers tighten the box by this many predicted std (41)
    u_min: [-0.2, -0.2]           # [m/s, rad/s] commands are saturated to [u_min, u_max]
    u_max: [0.2, 0.2]
    visibility_filter: true       # apply the input nearest the plan's first one whose predicted next (x_i, y_i)
                                  #     stays in the box (tightened, less the margin below), and from which some
                                  #     next input keeps the one after in it too; not in the paper
    filter_error_window: 30       # [transitions] margin = the largest recent one-step prediction error (1 s)
    gp_budget: 200                # GP training points kept
    goal_tolerance: [0.01, 0.01, 0.035]  # |e_x|, |e_y|, |e_theta| [rad] counted as reached: zero Twist
    horizon: 20
    iterations: 10                # C, fewer once converged (~8 on average, ~14 ms a solve in the sim); the
                                  #     paper's C = 2 left the turn rate alternating between its bounds
    cold_start_iterations: 50     # from no warm start (first step, after any stop): to convergence (0 = the
                                  #     scenario's: 50 experiment, C table1);
                                  #     C = 2 from zeros planned out of the box at o0 and reversed the tag
                                  #     out of the image (~35 ms once, exempt from the deadline)
    solve_ahead: false            # true: answer each feature at once from a solution prepared for its predicted
                                  #     state (iLQR gain on the difference) and solve after the command is out;
                                  #     measured in 30 s real-time sim runs: image->Twist p99 26-62 ms (40-60
                                  #     without), but 3 of 5 reached the tolerance (at 12.6-18.0 s; without: 4 of
                                  #     4, at 12.8-16.9 s), so Algorithm 1's order stays the default
    ahead_tolerance: 0.05         # solve_ahead: a state further than this from its prediction is solved in full
    solve_budget: 0.010           # [s] no iLQR iteration after the first ends later into a warm solve:
                                  #     C = 10 is ~14 ms uncontended, and the frame is 33 ms with perception in it
    cold_solve_budget: 0.1        # [s] the same for a cold solve (cold_start_iterations, exempt from deadline):
                                  #     with a 200-point GP from gp_file, 50 cold iterations took 0.4-0.8 s,
                                  #     longer than timeout (each command then answered inputs too old)
    solver_threads: 1             # 1: a solve on the executor's thread only; 2: its forward passes share each
                                  #     stage's GP outputs with a second thread (the same commands, sooner). 2 only
                                  #     with a core to spare beside the camera driver and perception: on 2 shared
                                  #     cores it made the sim loop's latency tail worse (p99 ~35 against ~30 ms)
    latency_budget: 0.0           # [s] the same counted from the image's stamp; off: a D435's stamps lag its
                                  #     frames' arrival by the USB transfer. Measure that age first (diagnostics'
                                  #     image_to_twist_ms less step_ms) and set it to that plus ~0.015
    gp_refit_every: 10            # refit the GP hyperparameters every 10 new points (~3 per second at 30 fps)
    terminal_hessian: exact       # exact | gauss-newton; with gauss-newton the lock-step experiment stalled at
                                  #     e_y = 0.016 (tolerance 0.01) for 60 s; exact reaches tolerance at ~12 s
    timeout: 0.25                 # [s] stale camera / gyro / odometry -> zero Twist
    deadline: 0.025               # [s] a 33 ms frame less ~6 ms of perception and a margin; a slower
                                  #     step (GP update + solve) publishes the fallback, counted on diagnostics
    deadline_fallback: tmpc       # tmpc: the nominal T-MPC's command for the same state (~1 ms) | zero
    gp_refit: background          # hyperparameter refits in a worker process, never on the control path
    watchdog_period: 0.05         # [s]
    diagnostics_period: 1.0       # [s]
    gp_file: ''                   # e.g. /home/turtlebot/gpmpc_gp.npz to keep the learned GP across runs
    gp_save_period: 10.0          # [s] save the learned GP to gp_file this often (0 = on shutdown only)
