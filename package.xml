<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>skidsync_ros</name>
  <version>0.1.0</version>
  <description>
    Set-theoretic, time-based departure synchronisation for fleets of skid-steered robots:
    LMI tube synthesis, exact forbidden departure windows, an online start-time
    coordinator, slip-aware trackers, a fleet simulator and a distance monitor.
  </description>
  <maintainer email="skidsync@example.com">skidsync_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Placeholders like the maintainer address: set them where the repository is published. -->
  <url type="website">https://example.com/skidsync_ros</url>
  <url type="repository">https://example.com/skidsync_ros.git</url>
  <url type="bugtracker">https://example.com/skidsync_ros/issues</url>

  <!-- ROS packages released into Jazzy (test/test_package_manifest.py checks that every
       module the package imports is declared here, and lists where each key was found in
       ros/rosdistro: jazzy/distribution.yaml for these, rosdep/python.yaml for the python3
       keys). -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <!-- launch/fleet.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <!-- rosdep keys of ros/rosdistro rosdep/python.yaml; on Ubuntu 24.04 the first four
       resolve to apt packages of the same name. -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- No Debian or Ubuntu package of cvxpy: this key installs cvxpy from PyPI with pip, and
       the cvxpy distribution depends on clarabel (the solver of the tube synthesis and of the
       window SOCPs, which call it directly), osqp
       and scs, so Clarabel needs no key of its own. Current cvxpy needs numpy >= 2: on
       Ubuntu 24.04 install it into a venv pinned to apt's numpy (README, Install). -->
  <exec_depend>python3-cvxpy-pip</exec_depend>
  <!-- rosbags (bag writing of the experiment tool) from PyPI. Added to ros/rosdistro by
       its pull request 37795 but not in the copy of rosdep/python.yaml we could read
       (README, "What cannot be checked here"). -->
  <exec_depend>python3-rosbags-pip</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
