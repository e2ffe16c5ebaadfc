# Paced overlay: load after paper_100hz.yaml or fast_1khz.yaml, e.g. the 1 kHz graph, one
# process per node (from the repository root), watchable live (ros2 topic echo /joint_states,
# PlotJuggler, rqt_plot):
#   P="--params-file config/fast_1khz.yaml --params-file config/paced.yaml"
#   ros2 run gpcleg_ros leg_plant      --ros-args $P
#   ros2 run gpcleg_ros gait_reference --ros-args $P
#   ros2 run gpcleg_ros gpc_controller --ros-args -r __node:=gpc_hip $P
#   ros2 run gpcleg_ros gpc_controller --ros-args -r __node:=gpc_knee $P
# or all four in one process:
#   ros2 run gpcleg_ros composed --nodes leg_plant,gait_reference,gpc_hip,gpc_knee --ros-args $P
# Paced is lockstep's protocol (the plant publishes /clock and steps when every expected
# controller has answered; the other nodes run on /clock, use_sim_time, exactly as with
# config/lockstep.yaml) plus a wall-clock floor: simulated time never runs ahead of the wall
# clock, and falls behind when the machine stalls instead of integrating without commands.
# The messages are those of a lockstep run, bit for bit, whatever the machine's load; the
# plant reports the real-time factor and the lag on /diagnostics. (As in lockstep.yaml, the
# nodes are listed one by one: a "/**" section would reach the plant too.)
leg_plant:
  ros__parameters:
    timing_mode: paced
    max_duration_s: 0.0            # run until stopped; > 0: stop at this simulated time

gait_reference:
  ros__parameters:
    use_sim_time: true
gpc_hip:
  ros__parameters:
    use_sim_time: true
gpc_knee:
  ros__parameters:
    use_sim_time: true
pid_hip:
  ros__parameters:
    use_sim_time: true
pid_knee:
  ros__parameters:
    use_sim_time: true
identifier:
  ros__parameters:
    use_sim_time: true
