"""Start the BEVDiffLoc localizer node with the installed parameter file (needs a full ROS 2 install).

    ros2 launch bevdiffloc_ros localizer.launch.py
    ros2 launch bevdiffloc_ros localizer.launch.py params_file:=/path/robot.yaml \\
        points_topic:=/velodyne_points rviz:=true

``params_file`` (default: ``share/bevdiffloc_ros/config/localizer.yaml``, the node's defaults, the
same file ``bag_to_poses --params-file`` reads) sets every parameter; ``points_topic`` remaps the
node's ``points`` input. Same as ``ros2 run bevdiffloc_ros localizer --ros-args --params-file FILE``.
``rviz:=true`` also starts RViz 2 with ``share/bevdiffloc_ros/rviz/localizer.rviz`` (the map, the pose
with its covariance, the hypotheses and TF).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "bevdiffloc_ros"
EXECUTABLE = "localizer"
PARAMS_FILE = os.path.join("config", "localizer.yaml")  # relative to the package's share directory
RVIZ_FILE = os.path.join("rviz", "localizer.rviz")


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory(PACKAGE)
    default_params = os.path.join(share, PARAMS_FILE)
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="ROS 2 parameter file of the localizer (config/localizer.yaml)"),
        DeclareLaunchArgument("points_topic", default_value="points",
                              description="sensor_msgs/PointCloud2 topic the localizer subscribes to"),
        Node(package=PACKAGE, executable=EXECUTABLE, name="localizer", output="screen",
             parameters=[LaunchConfiguration("params_file")],
             remappings=[("points", LaunchConfiguration("points_topic"))]),
        DeclareLaunchArgument("rviz", default_value="false",
                              description="also start RViz 2 with the package's display config"),
        Node(package="rviz2", executable="rviz2", name="rviz2", output="screen",
             arguments=["-d", os.path.join(share, RVIZ_FILE)],
             condition=IfCondition(LaunchConfiguration("rviz"))),
    ])
