<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>dnce_ros</name>
  <version>0.1.0</version>
  <description>Goal-reaching robot policies trained by Distributional NCE: a MuJoCo sim bridge,
    a policy node that takes geometry_msgs/PoseStamped goals, and a learner node.</description>
  <maintainer email="dnce_ros@example.com">dnce_ros developers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every package the code imports (test/test_package_xml.py reads the imports with ast
       and compares them with this list). -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-pil</exec_depend>
  <!-- rosdep keys that install from pip (rosdistro rosdep/python.yaml). python3-torch is the
       distribution's torch; requirements.txt pins the version the checkpoints were made with. -->
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-mujoco-pip</exec_depend>
  <exec_depend>python3-gymnasium-pip</exec_depend>
  <exec_depend>python3-gymnasium-robotics-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-stable-baselines3-pip</exec_depend>
  <!-- safetensors, metaworld and ray have no rosdep key: they come from requirements.txt. -->

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
