"""ros2 launch lb_consensus lb.launch.py scenario:=CONFIG [namespace:=NS] [mode:=jobs] [bag:=DIR]

A whole run as ``lb-launch`` starts it: one process per agent, the topology manager, the job
source, the bag recorder (with ``bag``) and the run coordinator, which starts the run once
everyone is discovered. The process list comes from the same function as lb-launch's
(``lb_consensus.nodes.launch_plan.plan``), so the two cannot drift apart. Needs ROS 2's
``launch`` (ros2launch); every process is an ExecuteProcess of the command ``ros2 run``
would use, so launch_ros is not needed.
"""

from __future__ import annotations

from pathlib import Path

ARGUMENTS = {
    'scenario': 'scenario YAML file (the shipped ones: share/lb_consensus/config/)',
    'namespace': 'ROS namespace of the whole run (empty: none)',
    'mode': "'' (the scenario's), 'paper' or 'jobs'",
    'bag': 'record a rosbag2 (MCAP) bag into this new directory (empty: no bag)',
    'tick_period': 'seconds per tick',
}
DEFAULTS = {'scenario': '', 'namespace': '', 'mode': '', 'bag': '', 'tick_period': '0.1'}


def commands(scenario: str, namespace: str = '', mode: str = '', bag: str = '',
             tick_period: str = '0.1') -> dict[str, list[str]]:
    """The run's processes (name -> command line), from the launch arguments."""
    from lb_consensus.core.scenario import load_scenario
    from lb_consensus.nodes.launch_plan import plan, Start

    if not scenario:
        raise ValueError('launch argument scenario: missing; give scenario:=CONFIG')
    config = Path(scenario).resolve()
    return plan(load_scenario(config), config, per_process=1, mode=mode or None,
                bag=Path(bag).resolve() if bag else None, tick_period=float(tick_period),
                start=Start(), run_namespace=namespace).commands


def generate_launch_description():
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, ExecuteProcess, OpaqueFunction
    from launch.substitutions import LaunchConfiguration

    def processes(context, *args, **kwargs):
        given = {k: LaunchConfiguration(k).perform(context) for k in ARGUMENTS}
        return [ExecuteProcess(cmd=cmd, name=name, output='screen')
                for name, cmd in commands(**given).items()]

    return LaunchDescription(
        [DeclareLaunchArgument(k, default_value=DEFAULTS[k], description=text)
         for k, text in ARGUMENTS.items()] + [OpaqueFunction(function=processes)])
