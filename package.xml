<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>dbicp_ros</name>
  <version>0.1.0</version>
  <description>
    LiDAR odometry with an honest uncertainty: point-to-plane ICP on consecutive scans and the
    6x6 covariance of each registration (analytic baselines, and the Deep Bayesian ICP
    covariance network of De Maio and Lacroix with Monte-Carlo dropout), published as
    nav_msgs/Odometry and geometry_msgs/PoseWithCovarianceStamped for an EKF.
  </description>
  <maintainer email="dbicp-ros@example.org">dbicp_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <!-- publish_tf: odom -> base_link on /tf (without tf2_msgs the node says so and publishes none) -->
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-pykdtree</exec_depend>
  <exec_depend>python3-threadpoolctl</exec_depend>
  <exec_depend>python3-torch</exec_depend>

  <!-- The replay, simulator and training tools (dbicp) need more: requirements/*.txt. -->
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-matplotlib</test_depend>
  <test_depend>python3-tqdm</test_depend>
  <test_depend>python3-open3d-pip</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
