# 1 kHz (Ts = 1 ms) with a design made for that rate: core.gpc.FAST_GPC (the lead's design,
# see its comment in gpcleg_ros/core/gpc.py): N2 = 100 (100 ms), Nu = 5, the T observer
# polynomial against angle-noise amplification, and the stage-1 reference feedforward (here the
# Table 1a lumped parameters; the identifier's model file replaces them and the models).
# The paper's 10 ms gains are not valid at 1 ms (model-notes.md). The PID keeps the paper's
# gains (N Ts = 0.05).
#   ros2 run gpcleg_ros composed --nodes leg_plant,gait_reference,gpc_hip,gpc_knee \
#       --ros-args --params-file config/fast_1khz.yaml [--params-file config/lockstep.yaml]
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
    rate_hz: 1000.0
    timing_mode: realtime
    command_mode: torque
    command_joints: [hip, knee]
    watchdog_periods: 50           # 50 ms: Python executors stall for several ms at times
    recovery_periods: 5
    initial_position_rad: [0.0, 0.0]
    initial_velocity_rad_s: [0.0, 0.0]
    sensor_noise: true
    seed: 0
    max_duration_s: 0.0
    clock_every_n_steps: 10        # lockstep: /clock at 100 Hz (saves ~25 % per step)
    diagnostics_period_s: 1.0
    executor: events

gait_reference:
  ros__parameters:
    point_spacing_s: 0.02          # 20 points per controller horizon; Hermite in between
    horizon_s: 0.5                 # >= N2 Ts = 0.1 s
    publish_rate_hz: 2.0           # 53 points per message (1 s ahead). Every message costs each
                                   # controller ~0.1-0.4 ms to read, mostly per message, not per
                                   # point: at 10 Hz that cost made most of the graph's own misses
                                   # at 1 kHz (bench/RESULTS.md); the values are the same either way
    stride_time_s: 1.09
    subject: ""
    side: R

gpc_hip:
  ros__parameters:
    joint: hip
    rate_hz: 1000.0
    command_mode: torque
    u_min_Nm: -74.16
    u_max_Nm: 74.16
    model_inertia_kgm2: 1.42       # FAST_GPC["hip"]: linearised about the mean posture
    model_damping_Nms: 0.6
    model_stiffness_Nm: 20.0
    n1: 1
    n2: 100
    nu: 5
    lambda: 1.0e-06
    t_filter: [0.95, 0.95]
    ki: 500.0
    feedforward_phi: [1.21775, 0.0672, 0.108064, 19.09026, 1.64808, 0.6, 0.25, 1.0, 0.75]

gpc_knee:
  ros__parameters:
    joint: knee
    rate_hz: 1000.0
    command_mode: torque
    u_min_Nm: -16.48
    u_max_Nm: 16.48
    model_inertia_kgm2: 0.116      # FAST_GPC["knee"]
    model_damping_Nms: 0.25
    model_stiffness_Nm: 1.6
    n1: 1
    n2: 100
    nu: 5
    lambda: 1.0e-07
    t_filter: [0.975, 0.975, 0.975]
    ki: 500.0
    feedforward_phi: [1.21775, 0.0672, 0.108064, 19.09026, 1.64808, 0.6, 0.25, 1.0, 0.75]

pid_hip:
  ros__parameters:
    joint: hip
    rate_hz: 1000.0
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
    rate_hz: 1000.0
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
    rate_hz: 1000.0
    excitation: fourier            # fourier (core excitation.DEFAULT_PLAN) | paper (Eqs. 30-31)
    duration_s: 47.0               # the whole plan: 21 s both joints, 13 s hip alone, 13 s knee alone
    ramp_s: 1.0
    output: identified_model.yaml
    bag_path: ""
    push_to: [""]                  # e.g. [gpc_hip, gpc_knee] to update running controllers
    regularization: 0.0
    # 12 Hz at 1 kHz, not the core default 8 Hz: the friction's reversals, spread by the
    # zero-phase low-pass, then fit within the 50 ms reversal guard. Measured (core, the 47 s
    # plan, the five patient presets; bench/RESULTS.md session 8): worst phi error noise-free
    # 2.26 -> 0.91 %, with sensor noise 2.30 -> 1.59 %. At 100 Hz 12 Hz is no better (8 Hz stays).
    cutoff_hz: 12.0
    shutdown_when_done: true

bag_recorder:
  ros__parameters:
    # What the experiment records; the output directory is given per run (-p output:=DIR).
    storage: mcap
    queue_depth: 5000              # covers a start-up at 1 kHz /joint_states with margin
    flush_period_s: 0.5            # bounds what a SIGKILL loses
