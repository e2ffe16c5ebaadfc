<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>gpcleg_ros</name>
  <version>0.1.0</version>
  <description>Emulated 2-DOF powered prosthetic leg (hip, knee) with DC motors, a human-gait
    reference, two-stage least-squares identification, decentralized GPC + integral
    compensator joint controllers and the PID baseline, as separate rclpy nodes.</description>
  <maintainer email="gpcleg-ros@example.com">gpcleg_ros developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-ruamel.yaml</exec_depend>
  <!-- rosbags and mcap (bag writing, reading, recovery) are not in rosdep:
       `pip install rosbags mcap` (README). -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
