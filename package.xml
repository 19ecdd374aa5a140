<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>lb_consensus</name>
  <version>0.1.0</version>
  <description>Networked load balancing by approximate consensus: the local voting protocol with a non-vanishing step size over ROS 2 (Amelina, Fradkov, Jiang, Vergados), its averaged-model theory, a simulator, and bag analysis against theory.</description>
  <maintainer email="lb-consensus@example.org">lb_consensus developers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS 2 packages -->
  <depend>rclpy</depend>
  <depend>std_msgs</depend>
  <depend>builtin_interfaces</depend>
  <depend>rcl_interfaces</depend>
  <depend>diagnostic_msgs</depend>
  <depend>action_msgs</depend>
  <depend>lb_consensus_msgs</depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- ros2 launch lb_consensus lb.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>ros2launch</exec_depend>

  <!-- Python (rosdep keys; the -pip ones install from PyPI) -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-ruamel.yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>

  <!-- tests (make test); without a rosdep key, from requirements.lock: cyclonedds (Python),
       mcap (Foxglove's reader) -->
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-timeout</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-mypy</test_depend>
  <test_depend>python3-ruff-pip</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
