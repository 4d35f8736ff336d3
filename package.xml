<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ocr_nodes</name>
  <version>0.1.0</version>
  <description>Online recognition of goal-directed human arm actions and inverse optimal control of their cost weights (optimal-control models of the human arm).</description>
  <maintainer email="maintainers@ocr-nodes.org">ocr_nodes maintainers</maintainer>
  <license>Apache-2.0</license>

  <depend>ocr_msgs</depend>
  <!-- ROS packages the nodes, the launch file and bag_player import -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- the numerical core (rosdep keys of rosdistro's rosdep/python.yaml; pinocchio is a
       ROS package) -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-sklearn</exec_depend>
  <exec_depend>casadi-pip</exec_depend>
  <exec_depend>pinocchio</exec_depend>
  <!-- no rosdep key for these (the last three run ocr fit-batch and the estimator's
       scheduler): pip install rosbags threadpoolctl dask distributed pyarrow (README, "The
       ROS-workspace way"); test/ros/test_package_manifest.py holds this list and the code's
       imports together.
       no-rosdep-key: rosbags threadpoolctl dask distributed pyarrow -->

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
