"""The whole vial insertion graph for ROS 2 launch: what `vial_system` starts, as Node actions.

    ros2 launch vial_insertion vial_system.launch.py fingertips:=digit seed:=3
    ros2 launch vial_insertion vial_system.launch.py backend:=urscript robot_ip:=192.168.56.101

Each node reads its installed parameter file (share/<package>/config/<node>.yaml); the
arguments below override the values that select a run. digit_tracker is started only with
`fingertips:=digit`: with rubber fingertips no DIGIT frame is ever published. Single scenario
values (`-p scene.<dotted.key>:=value` of ur5_bridge) are not arguments here: give a scenario
YAML with `scenario:=/path/to/file.yaml`, or use `vial_system --set KEY=VALUE`. With
`backend:=urscript` the bridge reads `ur5_bridge_urscript.yaml` and `robot_ip`, the scenario
arguments do not apply, and the orchestrator judges by the paper's placed test (no
/sim/truth), as `vial_system --backend urscript --robot-ip ADDRESS` does. With the mujoco
backend rack_detector and the orchestrator take the cell's nominal geometry from the scenario
(vial_insertion.system.scenario_geometry, as vial_system does); `camera_calibration:=FILE`
gives rack_detector a hand-eye calibration (vial_calibrate_hand_eye's file).
On this workspace's wheel-only environment launch is not installed; `vial_system` is.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, SetEnvironmentVariable
from launch.conditions import IfCondition
from launch.substitutions import EnvironmentVariable, LaunchConfiguration, PythonExpression
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def _params_file(package, node):
    return os.path.join(get_package_share_directory(package), 'config', f'{node}.yaml')


def generate_launch_description():
    backend = LaunchConfiguration('backend')
    fingertips = LaunchConfiguration('fingertips')
    use_sim_time = ParameterValue(LaunchConfiguration('use_sim_time'), value_type=bool)
    arguments = [
        DeclareLaunchArgument(
            'backend', default_value='mujoco', choices=['mujoco', 'urscript'],
            description="ur5_bridge backend: 'mujoco' (the simulated cell) or 'urscript' "
                        '(a real UR5 through ur-rtde; needs robot_ip)'),
        DeclareLaunchArgument(
            'robot_ip', default_value='',
            description="the UR controller's address (urscript backend)"),
        DeclareLaunchArgument(
            'scenario', default_value='reference',
            description="scenario name in ur5_driver_sim's config/scenarios/ or a path to a "
                        'scenario YAML (mujoco backend)'),
        DeclareLaunchArgument(
            'fingertips', default_value='rubber', choices=['rubber', 'digit'],
            description='fingertip kind (scenario key gripper.fingertips); digit also starts '
                        'digit_tracker'),
        DeclareLaunchArgument(
            'seed', default_value='0',
            description='scene seed at start (later scenes come from /sim/reset)'),
        DeclareLaunchArgument(
            'real_time_factor', default_value='1.0',
            description='simulated s per wall s; 0 = as fast as the host allows'),
        DeclareLaunchArgument(
            # Simulated time comes from the mujoco backend's /clock; a real cell has none.
            'use_sim_time', choices=['true', 'false'],
            default_value=PythonExpression(["'true' if '", backend, "' == 'mujoco' else 'false'"]),
            description='every node on /clock (default: true with the mujoco backend)'),
        DeclareLaunchArgument(
            # As vial_system: the simulated DIGITs come calibrated (vial_calibrate_tactile
            # measured the shipped file); a real cell needs its own.
            'tactile_calibration',
            default_value=PythonExpression([
                "'", os.path.join(get_package_share_directory('vial_tactile'), 'config',
                                  'digit_calibration_sim.yaml'),
                "' if '", backend,
                "' == 'mujoco' else '~/.ros/vial_tactile/digit_calibration.yaml'"]),
            description="digit_tracker's calibration_file (default: the simulated DIGITs' "
                        'shipped calibration with the mujoco backend, ~/.ros/vial_tactile/'
                        'digit_calibration.yaml otherwise)'),
        DeclareLaunchArgument(
            'camera_calibration', default_value='',
            description="rack_detector's camera_calibration_file: a hand-eye calibration of "
                        "vial_calibrate_hand_eye ('' = the nominal camera_mount_* parameters)"),
    ]
    simulated = IfCondition(PythonExpression(["'", backend, "' == 'mujoco'"]))
    real = IfCondition(PythonExpression(["'", backend, "' == 'urscript'"]))
    real_bridge = Node(
        package='ur5_driver_sim', executable='ur5_bridge', name='ur5_bridge', output='screen',
        condition=real, parameters=[_params_file('ur5_driver_sim', 'ur5_bridge_urscript'), {
            'use_sim_time': use_sim_time,
            'backend': 'urscript',
            'robot_ip': ParameterValue(LaunchConfiguration('robot_ip'), value_type=str),
        }])
    bridge = Node(
        package='ur5_driver_sim', executable='ur5_bridge', name='ur5_bridge', output='screen',
        condition=simulated, parameters=[_params_file('ur5_driver_sim', 'ur5_bridge'), {
            'use_sim_time': use_sim_time,
            'backend': ParameterValue(backend, value_type=str),
            'scenario': ParameterValue(LaunchConfiguration('scenario'), value_type=str),
            'seed': ParameterValue(LaunchConfiguration('seed'), value_type=int),
            'real_time_factor': ParameterValue(LaunchConfiguration('real_time_factor'),
                                               value_type=float),
            'scene.gripper.fingertips': ParameterValue(fingertips, value_type=str),
        }])

    def node(package, name, extra=None, **kwargs):
        return Node(package=package, executable=name, name=name, output='screen',
                    parameters=[_params_file(package, name),
                                dict({'use_sim_time': use_sim_time}, **(extra or {}))],
                    **kwargs)

    # The stack's Fast DDS profile (vial_common/config/fastdds_profile.xml), unless one is set.
    profile = SetEnvironmentVariable('FASTRTPS_DEFAULT_PROFILES_FILE', EnvironmentVariable(
        'FASTRTPS_DEFAULT_PROFILES_FILE', default_value=os.path.join(
            get_package_share_directory('vial_common'), 'config', 'fastdds_profile.xml')))
    return LaunchDescription(arguments + [
        profile,
        bridge,
        real_bridge,
        OpaqueFunction(function=_geometry_nodes(node, backend)),
        Node(package='vial_tactile', executable='digit_tracker', name='digit_tracker',
             output='screen', parameters=[
                 _params_file('vial_tactile', 'digit_tracker'),
                 {'use_sim_time': use_sim_time,
                  'calibration_file': ParameterValue(LaunchConfiguration('tactile_calibration'),
                                                     value_type=str)}],
             condition=IfCondition(PythonExpression(["'", fingertips, "' == 'digit'"]))),
        node('vial_insertion', 'force_monitor'),
        node('vial_insertion', 'search_planner'),
    ])


def _geometry_nodes(node, backend):
    """rack_detector and the orchestrator, with the scenario's nominal geometry in simulation."""
    def make(context):
        simulated = context.perform_substitution(backend) == 'mujoco'
        geometry = {}
        if simulated:
            from ur5_driver_sim.scenario import load_scenario
            from vial_insertion.system import scenario_geometry
            geometry = scenario_geometry(load_scenario(
                context.perform_substitution(LaunchConfiguration('scenario'))))
        detector = dict(geometry.get('rack_detector', {}), camera_calibration_file=ParameterValue(
            LaunchConfiguration('camera_calibration'), value_type=str))
        # No /sim/truth on a real cell: trials are judged by the paper's placed test.
        orchestrator = dict(geometry.get('orchestrator', {}), use_truth=simulated)
        return [node('vial_perception', 'rack_detector', extra=detector),
                node('vial_insertion', 'orchestrator', extra=orchestrator)]
    return make
