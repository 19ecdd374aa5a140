<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>lb_consensus</name>
  <version>0.1.0</version>
  <description>Networked load balancing by approximate consensus: the local voting protocol with a non-vanishing step size over ROS 2 (Amelina, Fradkov, Jiang, Vergados), its averaged-model theory, a simulator, and bag analysis against theory.</description>
  <maintainer email="lb-consensus@example.org">lb_consensus developers</maintainer>
  <license>Apache-2.0</license>

  <depend>rclpy</depend>
  <depend>std_msgs</depend>
  <depend>builtin_interfaces</depend>
  <depend>lb_consensus_msgs</depend>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
