"""ROS 2 launch file (needs a full ROS 2 Jazzy install with ros2launch and ros2bag).

ros2 launch gevbev_ros gevbev.launch.py bag:=/path/to/bag cavs:=641,650,659 rate:=1.0
Starts one cav_node per CAV (the first id is the ego), the ego_node, the cpm_meter and
`ros2 bag play`. Inside this repository without the ros2 CLI, `gevbev demo` does the same.
"""

from launch.actions import DeclareLaunchArgument, ExecuteProcess, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription


def _nodes(context, *args, **kwargs):
    cavs = [c for c in LaunchConfiguration("cavs").perform(context).split(",") if c]
    share = FindPackageShare("gevbev_ros").perform(context)
    ckpt = LaunchConfiguration("checkpoint").perform(context)
    actions = [
        Node(
            package="gevbev_ros",
            executable="cav_node",
            name=f"cav_node_{cav}",
            parameters=[f"{share}/config/cav_node.yaml", {"cav_id": cav, "checkpoint": ckpt}],
            output="screen",
        )
        for cav in cavs
    ]
    actions.append(
        Node(
            package="gevbev_ros",
            executable="ego_node",
            parameters=[
                f"{share}/config/ego_node.yaml",
                {"ego_id": cavs[0], "cavs": cavs[1:], "checkpoint": ckpt},
            ],
            output="screen",
        )
    )
    actions.append(Node(package="gevbev_ros", executable="cpm_meter", output="screen"))
    actions.append(
        ExecuteProcess(
            cmd=[
                "ros2",
                "bag",
                "play",
                LaunchConfiguration("bag"),
                "--rate",
                LaunchConfiguration("rate"),
            ],
            output="screen",
        )
    )
    return actions


def generate_launch_description():
    return LaunchDescription(
        [
            DeclareLaunchArgument("bag", description="rosbag2 directory (gevbev convert)"),
            DeclareLaunchArgument("cavs", description="comma-separated CAV ids, ego first"),
            DeclareLaunchArgument("rate", default_value="1.0"),
            DeclareLaunchArgument("checkpoint", default_value=""),
            OpaqueFunction(function=_nodes),
        ]
    )
