"""ROS 2 launch file for `memvln-edge ros2` (docs/deployment.md, "The ROS 2 node").

    ros2 launch docs/ros2/memvln_edge.launch.py bundle:=/opt/memvln/bundle-int8 \
        instruction:="go to the kitchen and stop at the fridge" namespace:=robot1 \
        image_topic:=/camera/color/image_raw cmd_vel:=/diff_drive_controller/cmd_vel

memvln-edge is a pip package, not a ROS package, so the node starts as a process (the
`memvln-edge` on PATH: the environment it was installed in must be active, or give the full
path). ros2 launch stops it with SIGINT: the node publishes a zero Twist at once, the control
loop's STOP, a last zero Twist, and exits 0. For a policy server, replace the bundle arguments
with `--server HOST:PORT --server-ca CA.pem --token-file TOKEN` (docs/deployment.md).
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.substitutions import LaunchConfiguration

ARGUMENTS = {
    "bundle": ("/opt/memvln/bundle-int8", "exported bundle directory"),
    "instruction": ("go down the hallway and stop at the red box", "navigation instruction"),
    "profile": ("cpu", "device profile name or .toml path"),
    "namespace": ("robot1", "the node's namespace (its topics are relative to it)"),
    "image_topic": ("/camera/color/image_raw", "sensor_msgs/Image topic"),
    "cmd_vel": ("cmd_vel", "geometry_msgs/Twist topic (relative: /<namespace>/cmd_vel)"),
    "records": ("file:/var/log/memvln/steps.jsonl", "where step records go (--sink)"),
}


def generate_launch_description() -> LaunchDescription:
    arg = LaunchConfiguration
    node = ExecuteProcess(
        cmd=[
            "memvln-edge",
            "ros2",
            "--bundle",
            arg("bundle"),
            "--profile",
            arg("profile"),
            "--instruction",
            arg("instruction"),
            "--image-topic",
            arg("image_topic"),
            "--cmd-vel",
            arg("cmd_vel"),
            "--sink",
            arg("records"),
            "--read-timeout",
            "1.0",  # no image for 1 s after the first: STOP (a stale camera)
            "--on-fault",
            "retry",  # STOP on each fault, then go on when frames come back
            "--ros-args",
            "-r",
            ["__ns:=/", arg("namespace")],
        ],  # fmt: skip
        name="memvln_edge",
        output="screen",
        sigterm_timeout="15",  # the node needs at most ~10 s after SIGINT (a step in flight)
    )
    declared = [
        DeclareLaunchArgument(k, default_value=v, description=d) for k, (v, d) in ARGUMENTS.items()
    ]
    return LaunchDescription([*declared, node])
