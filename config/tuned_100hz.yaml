# This project's design at 100 Hz (Ts = 10 ms; issue 11's target for the 100 Hz run): the
# paper's setup (its SISO models as the starting point, Ki = 500 N m/(rad s), its PID gains)
# with the GPC+I horizons, lambdas and observer polynomials retuned on the emulated leg, with
# the identified model and its stage-1 feedforward (which the experiment's model file brings).
# Chosen from a sweep of the core loop (N2 10-40, Nu 2-4, lambda x 0.1-3, T none / 1 - a q^-1
# with a 0.3-0.8; bench/RESULTS.md session 7). Measured, 10 strides, the default experiment:
# RMSE 0.150 / 0.238 deg (hip / knee) against 0.366 / 0.961 deg for the paper's design, and
# torque noise (the command with sensor noise minus the same run without it) 1.54 / 0.31 N m
# against 4.85 / 0.52 N m.
#
# Realtime (wall clock), one process per node:
#   ros2 run gpcleg_ros leg_plant      --ros-args --params-file config/tuned_100hz.yaml
#   ros2 run gpcleg_ros gait_reference --ros-args --params-file config/tuned_100hz.yaml
#   ros2 run gpcleg_ros gpc_controller --ros-args -r __node:=gpc_hip  --params-file config/tuned_100hz.yaml
#   ros2 run gpcleg_ros gpc_controller --ros-args -r __node:=gpc_knee --params-file config/tuned_100hz.yaml
# (pid_controller with -r __node:=pid_hip / pid_knee instead for the baseline.)
# Or in one process:
#   ros2 run gpcleg_ros composed --nodes leg_plant,gait_reference,gpc_hip,gpc_knee \
#       --ros-args --params-file config/tuned_100hz.yaml
# Lockstep (deterministic, as fast as the machine allows): add config/lockstep.yaml after
# this file (a later --params-file overrides an earlier one).
#
# Every value here is also the node's built-in default (the file spells them out), but for
# the writer pinning lists (state_writers, <joint>_command_writers), which default to any node.
# YAML note: rcl refuses lists that mix ints and floats -- write 0.0, not 0.

# The joint actuators, shared by leg_plant and the controllers: a "/**" section reaches every
# node, and each declares only what it uses (the plant both motors, a controller its joint's,
# which voltage command mode converts torque to volts with), so the controllers' motor is the
# plant's by construction. Values: the datasheet defaults (core.actuator.DEFAULT_MOTORS, maxon
# EC-4pole 30 305014 + ESCON 70/10), written out exactly. Change a motor here, not in a node's
# section: rcl applies sections in file order, so a node section below would override this one
# for that node alone (and the controller would convert with another motor than the plant's).
/**:
  ros__parameters:
    # The controllers answer states of the plant alone (writer pinning, nodes/pinned_input.py).
    state_writers: [leg_plant]
    hip_motor.rotor_inertia_kgm2: 3.33e-06           # 33.3 g cm^2
    hip_motor.viscous_friction_Nms: 5.677657224963043e-06   # Kt I0 / w0 (assumption)
    hip_motor.torque_constant_NmA: 0.0206
    hip_motor.back_emf_Vs: 0.02053612168927682       # 60 / (2 pi 465 rpm/V)
    hip_motor.resistance_ohm: 0.21
    hip_motor.gear_ratio: 150.0
    hip_motor.supply_voltage_V: 36.0
    hip_motor.current_limit_A: 24.0                  # peak joint torque 74.16 N m
    hip_motor.max_output_fraction: 0.95              # winding voltage up to 34.2 V
    knee_motor.rotor_inertia_kgm2: 3.33e-06
    knee_motor.viscous_friction_Nms: 5.677657224963043e-06
    knee_motor.torque_constant_NmA: 0.0206
    knee_motor.back_emf_Vs: 0.02053612168927682
    knee_motor.resistance_ohm: 0.21
    knee_motor.gear_ratio: 50.0
    knee_motor.supply_voltage_V: 36.0
    knee_motor.current_limit_A: 16.0                 # peak joint torque 16.48 N m
    knee_motor.max_output_fraction: 0.95

leg_plant:
  ros__parameters:
    # Writer pinning (nodes/pinned_input.py): the only nodes that may drive each joint; the
    # first of them to send a valid command is pinned, any other writer is refused (ERROR).
    hip_command_writers: [gpc_hip, pid_hip, identifier]
    knee_command_writers: [gpc_knee, pid_knee, identifier]
    rate_hz: 100.0
    timing_mode: realtime          # realtime | lockstep
    command_mode: torque           # torque (N m, current-controlled drive) | voltage (V)
    command_joints: [hip, knee]
    watchdog_periods: 10           # realtime: periods without a fresh command -> safe state
    recovery_periods: 3            # consecutive fresh commands that leave the safe state
    initial_position_rad: [0.0, 0.0]
    initial_velocity_rad_s: [0.0, 0.0]
    sensor_noise: true
    seed: 0
    max_duration_s: 0.0            # 0 = run until stopped
    diagnostics_period_s: 1.0
    executor: events

gait_reference:
  ros__parameters:
    point_spacing_s: 0.02          # 50 Hz grid; controllers interpolate (cubic Hermite)
    horizon_s: 0.5                 # >= the longest controller horizon (hip N2 Ts = 0.22 s)
    publish_rate_hz: 10.0
    stride_time_s: 1.09            # Bovi et al. 2011
    subject: ""                    # "" = Fukuchi 2018 mean gait
    side: R
    diagnostics_period_s: 1.0

gpc_hip:
  ros__parameters:
    joint: hip
    rate_hz: 100.0
    command_mode: torque
    u_min_Nm: -74.16               # +- peak joint torque of the default hip actuator
    u_max_Nm: 74.16
    model_inertia_kgm2: 1.103      # paper Phi_1 = [a, b, c]
    model_damping_Nms: 1.79
    model_stiffness_Nm: 20.89
    n1: 1
    n2: 17
    nu: 2
    lambda: 3.0e-06                # 0.3 x the paper's (rescaled to the identified inertia)
    t_filter: [0.8]                # T = 1 - 0.8 q^-1: the angle noise stays out of the torque
    ki: 500.0
    feedforward_phi: []            # the identified model file brings the stage-1 phi

gpc_knee:
  ros__parameters:
    joint: knee
    rate_hz: 100.0
    command_mode: torque
    u_min_Nm: -16.48
    u_max_Nm: 16.48
    model_inertia_kgm2: 0.0613     # paper Phi_2
    model_damping_Nms: 0.398
    model_stiffness_Nm: 1.6677
    n1: 1
    n2: 12
    nu: 4
    lambda: 7.05e-04               # 0.5 x the paper's
    t_filter: [0.3]
    ki: 500.0
    feedforward_phi: []

pid_hip:
  ros__parameters:
    joint: hip
    rate_hz: 100.0
    command_mode: torque
    u_min_Nm: -74.16
    u_max_Nm: 74.16
    kp: 200.0
    ki: 2.0
    kd: 5.0
    n_filter: 50.0

pid_knee:
  ros__parameters:
    joint: knee
    rate_hz: 100.0
    command_mode: torque
    u_min_Nm: -16.48
    u_max_Nm: 16.48
    kp: 50.0
    ki: 2.0
    kd: 1.0
    n_filter: 50.0

identifier:
  ros__parameters:
    # Answers every state for both joints while it runs, like the two controllers: run it
    # instead of them, at the plant's rate (torque command mode).
    mode: experiment               # experiment | listen (walking, closed loop) | bag
    bag_data: excitation           # mode bag: excitation | walking
    rate_hz: 100.0
    excitation: fourier            # fourier (core excitation.DEFAULT_PLAN) | paper (Eqs. 30-31)
    duration_s: 47.0               # the whole plan: 21 s both joints, 13 s hip alone, 13 s knee alone
    ramp_s: 1.0
    output: identified_model.yaml
    bag_path: ""
    push_to: [""]                  # e.g. [gpc_hip, gpc_knee] to update running controllers
    regularization: 0.0
    cutoff_hz: 0.0                 # 0 = the core default (8 Hz)
    shutdown_when_done: true

bag_recorder:
  ros__parameters:
    # What the experiment records; the output directory is given per run (-p output:=DIR).
    storage: mcap
    queue_depth: 5000              # covers a start-up at 1 kHz /joint_states with margin
    flush_period_s: 0.5            # bounds what a SIGKILL loses
