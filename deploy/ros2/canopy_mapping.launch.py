"""Canopy where octomap_server was: `ros2 launch canopy_mapping.launch.py`.

The only change from an octomap_server launch file is the Node's package and executable
(`canopy-ros2` on PATH: `cargo install --path client/ros2`); its name, parameters and
remappings stay. `server:=http://mapper:50051` feeds a shared Canopy server instead of the
node's in-process one.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node

PARAMETERS = {
    "resolution": 0.05,
    "frame_id": "map",
    "sensor_model.max_range": 30.0,
    "sensor_model.hit": 0.7,
    "sensor_model.miss": 0.4,
    "sensor_model.min": 0.12,
    "sensor_model.max": 0.97,
    "occupancy_min_z": 0.1,
    "occupancy_max_z": 2.0,
    # Canopy's own: at most 2 map publications a second.
    "publish_rate": 2.0,
}


def canopy(arguments, condition):
    return Node(
        # was: package="octomap_server", executable="octomap_server_node",
        executable="canopy-ros2",
        name="octomap_server",
        output="screen",
        # The node's own options; launch puts its --ros-args after them.
        arguments=arguments,
        parameters=[PARAMETERS],
        remappings=[("cloud_in", LaunchConfiguration("cloud_in"))],
        condition=condition,
    )


def generate_launch_description():
    server = LaunchConfiguration("server")
    remote = PythonExpression(["'", server, "' != ''"])
    return LaunchDescription([
        DeclareLaunchArgument("cloud_in", default_value="/points"),
        DeclareLaunchArgument("server", default_value=""),
        canopy(["--server", server], IfCondition(remote)),
        canopy([], UnlessCondition(remote)),
    ])
