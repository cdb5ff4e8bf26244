# gpmpc_ros parameters for the simulated loop: `gpmpc loop` (lock-step; --real-time), or the four nodes by
# hand, each in a shell at the repository root that first sets the Fast DDS profile `gpmpc loop` uses
# (a 16 MB shared-memory segment: with the default 512 kB one the 921 kB frames go as UDP fragments and
# most are lost, 72 features from 240 frames in 8 s, against 240 of 241 with it):
#   export FASTRTPS_DEFAULT_PROFILES_FILE=$PWD/config/fastdds_loop.xml
# Lock-step, as set below (the sim publishes /clock and waits for each command):
#   sim_robot_node  --ros-args --params-file config/sim.yaml
#   perception_node --ros-args --params-file config/sim.yaml -p use_sim_time:=true
#   gyro_node       --ros-args --params-file config/sim.yaml -p use_sim_time:=true -p gyro_node:report_calibration:=true
#   controller_node --ros-args --params-file config/sim.yaml -p use_sim_time:=true
# Real time (no /clock, so no use_sim_time; GP refits off the control path, each feature acted on at once):
#   sim_robot_node  --ros-args --params-file config/sim.yaml -p sim_robot_node:lockstep:=false
#   perception_node --ros-args --params-file config/sim.yaml
#   gyro_node       --ros-args --params-file config/sim.yaml
#   controller_node --ros-args --params-file config/sim.yaml -p controller_node:gp_refit:=background \
#                   -p controller_node:wait_for_stamps:=false
# Defaults are the paper's experiment (DESIGN.md §4): o0 = [0.5, 0.07, -pi/6, 0, 0], o* = [-0.15, 0.2, 0, 0, 0].
# A parameter a node's section below sets takes `-p NODE:NAME:=VALUE` after the file: ROS 2 ignores a plain
# `-p NAME:=VALUE` for it (the node refuses to start on one); use_sim_time, which no section sets, takes either.
# Topics are the nodes' defaults (camera/color/image_raw, imu, odom, cmd_vel); no remaps needed.
/**:
  ros__parameters:
    y_c: 0.2                      # [m] tag centre height above the optical axis; plant and controller must agree

sim_robot_node:
  ros__parameters:
    plant: experiment             # PlantConfig preset: eq. (64) lag (a = 0.5 per 0.05 s) + small sensor noise
    initial_state: [0.5, 0.07, -0.5235987755982988, 0.0, 0.0]   # o0 [x, y, theta rad, v m/s, w rad/s]
                                  #     the tag wholly in the image and >= 16 px across, or it does not start
    frame_rate: 30.0              # [Hz] D435 colour stream rate of the paper
    lockstep: true                # publish /clock, wait for each command (DESIGN.md §5a); false = real time
    lockstep_timeout: 10.0        # [s wall] step on without a command after this long (a GP refit can take seconds)
    wait_for_recorder: false      # lock-step: frame 0 also waits for a recorder (gpmpc loop sets true), so a
                                  #     recording starts where the run does and the gyro sees its IMU samples
    resend_period: 0.1            # [s wall] resend a frame perception did not answer (lost best-effort image)
    cmd_timeout: 0.6              # [s] stop on a stale command, as kobuki_ros' stock YAML
    tag_size: 0.16                # [m] black square; with y_c = 0.2 all four corners stay in the 640x480
                                  #     image from o0 to o* (corner x <= 0.532 at o0, image edge 0.536)
    tag_id: 0
    fx: 607.5                     # [px] the paper's D435 intrinsics with positive focal lengths
    fy: 606.2
    cx: 325.5
    cy: 243.8
    width: 640
    height: 480
    pixel_noise: 2.0              # [grey levels] std of image noise
    seed: 0

perception_node:
  ros__parameters:
    family: tag36h11
    tag_id: 0                     # -1 follows the largest tag
    quad_decimate: 2.0            # 2: ~6 ms per 640x480 frame; 1 finds tags below ~40 px but costs ~20 ms
    nthreads: 1
    roi_margin: 0.5               # search 0.5 tag sizes around the last detection first (~1 ms); 0 = whole frame

gyro_node:
  ros__parameters:
    initial_heading: -0.5235987755982988   # [rad] theta at the start (-pi/6); target theta* = 0
    bias_duration: 0.5            # [s] still period for the gyro bias (the sim starts at rest)
    max_still_rate: 0.05          # [rad/s] largest |mean| and spread of the still period's rates (Kobuki bias
                                  #     ~0.01): a period beyond it (the robot moved) is refused, warned, restarted
    report_calibration: false     # gpmpc loop sets it in lock-step: z = NaN during the still period

controller_node:
  ros__parameters:
    scenario: experiment          # ControllerConfig.experiment: Q, R, box, |v|, |w| <= 0.2, T = 1/30 s;
                                  #     Q, R, o_star, box_min, box_max, b1, b2, quantile, u_min, u_max, eta,
                                  #     lam, alpha, visibility_filter, filter_error_window, propagation, gp_budget,
                                  #     gp_keep and goal_tolerance take
                                  #     the scenario's values unless set here (see
                                  #     config/turtlebot2.yaml); `gpmpc loop --scenario table1` swaps the preset
    kind: gpmpc                   # gpmpc | tmpc | qgpmpc
    horizon: 20                   # M
    iterations: 0                 # C, fewer once converged; 0 = the scenario's: 10 experiment (C = 2 never
                                  #     converged there: turn rate alternating between its bounds, 1 of 6
                                  #     lock-step starts off at 40 s), 2 table1 (the paper's)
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
    solve_budget: 0.0             # [s] no iLQR iteration after the first ends later into a warm solve; 0 =
                                  #     none (lock-step: reproducible); `gpmpc loop --real-time` sets 0.010
    cold_solve_budget: 0.0        # [s] the same for a cold solve (first step, after any stop); 0 = none;
                                  #     `gpmpc loop --real-time` sets 0.1
    solver_threads: 1             # 1: a solve on the executor's thread only; 2: its forward passes share each
                                  #     stage's GP outputs with a second thread (the same commands, sooner). 1 here:
                                  #     beside perception and the sim on 2 cores, 2 made the latency's tail worse
                                  #     (real-time loop p99 29.9-39.9 ms, max to 351, against 27.8-32.5 and 115)
    latency_budget: 0.0           # [s] the same counted from the image's stamp (real time only: 0 with
                                  #     use_sim_time); `gpmpc loop --real-time` sets 0.020
    gp_refit_every: 10            # refit the GP hyperparameters every 10 new points (~3 per second at 30 fps)
    terminal_hessian: exact       # exact | gauss-newton; with gauss-newton the lock-step experiment stalled at
                                  #     e_y = 0.016 (tolerance 0.01) for 60 s; exact reaches tolerance at ~12 s
    timeout: 0.25                 # [s] stale feature / heading / odometry -> zero Twist
    deadline: 0.0                 # [s] none in lock-step: the sim waits for the solve, and a fallback taken
                                  #     on wall time would make the run differ from its replay
    deadline_fallback: tmpc       # with a deadline (real time): tmpc | zero
    gp_refit: inline              # lock-step: inline refits (~50 ms each, the sim waits) make the run
                                  #     deterministic, so `gpmpc replay` reproduces its commands;
                                  #     --real-time runs use background (off the control path)
    wait_for_stamps: true         # lock-step: each feature with the heading and odometry of its own frame,
                                  #     whatever order they arrive in (as `gpmpc replay` pairs them);
                                  #     --real-time runs act on each feature at once, as on the robot
    watchdog_period: 0.05         # [s]
    diagnostics_period: 1.0       # [s]
    gp_file: ''                   # '' = fresh GP each start; a path = load at start, save periodically and on shutdown
    gp_save_period: 10.0          # [s] save the learned GP to gp_file this often (0 = on shutdown only)
