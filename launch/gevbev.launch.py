"""ROS 2 launch file: the suite `gevbev demo` runs, for a ROS 2 Jazzy install with ros2launch.

ros2 launch gevbev_ros gevbev.launch.py [bag:=/path/to/bag] [cavs:=641,650,659] [rate:=1.0]
  [localhost_only:=false]  (default true: DDS discovery on this host only)
Without bag: the sample bag installed in the package's share; without cavs: every CAV of the
bag (a /cav_<id>/lidar/points topic), sorted, the first the ego (as `gevbev demo`).
Starts one cav_node per CAV in /cav_<id> (the first id is the ego), the ego's ego_node, the
gt_monitor, the cpm_meter and `ros2 bag play`; the nodes' private topics are remapped to the
shared names exactly as the demo does (gevbev_ros.topics). Without the ros2 CLI (the pip
wheels), `gevbev demo` does the same.
"""

from launch.actions import (
    DeclareLaunchArgument,
    ExecuteProcess,
    OpaqueFunction,
    SetEnvironmentVariable,
)
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from gevbev_ros.topics import (
    cav_remaps,
    ego_remaps,
    monitor_remaps,
    vehicle_namespace,
)
from launch import LaunchDescription

MODES = ["cpm_all", "cpm_road", "share_all"]


def _nodes(context, *args, **kwargs):
    cavs = [c for c in LaunchConfiguration("cavs").perform(context).split(",") if c]
    if not cavs:
        from pathlib import Path

        from gevbev_ros.demo import bag_cavs

        cavs = bag_cavs(Path(LaunchConfiguration("bag").perform(context)))
    share = FindPackageShare("gevbev_ros").perform(context)
    ckpt = LaunchConfiguration("checkpoint").perform(context)
    deadline = float(LaunchConfiguration("deadline_ms").perform(context))
    ego, coops = cavs[0], cavs[1:]
    actions = [
        Node(
            package="gevbev_ros",
            executable="cav_node",
            name="cav_node",
            namespace=vehicle_namespace(cav),
            parameters=[f"{share}/config/cav_node.yaml", {"cav_id": cav, "checkpoint": ckpt}],
            remappings=list(cav_remaps(cav).items()),
            output="screen",
        )
        for cav in cavs
    ]
    actions.append(
        Node(
            package="gevbev_ros",
            executable="ego_node",
            name="ego_node",
            namespace=vehicle_namespace(ego),
            parameters=[
                f"{share}/config/ego_node.yaml",
                {
                    "ego_id": ego,
                    "cavs": coops,
                    "modes": MODES,
                    "checkpoint": ckpt,
                    "deadline_ms": deadline,
                },
            ],
            remappings=list(ego_remaps(ego, coops, MODES).items()),
            output="screen",
        )
    )
    actions.append(
        Node(
            package="gevbev_ros",
            executable="gt_monitor",
            name="gt_monitor",
            parameters=[{"ego_id": ego, "modes": MODES}],
            remappings=list(monitor_remaps(ego, MODES).items()),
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
            DeclareLaunchArgument(
                "bag",
                default_value=PathJoinSubstitution(
                    [FindPackageShare("gevbev_ros"), "bags", "sample"]
                ),
                description="rosbag2 directory (gevbev convert); default: the sample bag",
            ),
            DeclareLaunchArgument(
                "cavs",
                default_value="",
                description="comma-separated CAV ids, ego first; default: every CAV of the bag",
            ),
            DeclareLaunchArgument("rate", default_value="1.0"),
            DeclareLaunchArgument("checkpoint", default_value=""),
            DeclareLaunchArgument(
                "deadline_ms", default_value="50.0", description="CPM response deadline"
            ),
            DeclareLaunchArgument(
                "localhost_only",
                default_value="true",
                description="discover DDS peers on this host only "
                "(ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST); false: keep the environment's",
            ),
            SetEnvironmentVariable(
                "ROS_AUTOMATIC_DISCOVERY_RANGE",
                "LOCALHOST",
                condition=IfCondition(LaunchConfiguration("localhost_only")),
            ),
            OpaqueFunction(function=_nodes),
        ]
    )
