"""ament_python package lb_consensus: one setup for colcon (ROS 2 install) and pip (the venv)."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'lb_consensus'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    package_data={package_name: ['py.typed']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools', 'numpy', 'scipy', 'pyyaml', 'rosbags', 'ruamel.yaml',
                      'matplotlib'],
    extras_require={'test': ['pytest', 'hypothesis']},
    zip_safe=True,
    maintainer='lb_consensus developers',
    maintainer_email='lb-consensus@example.org',
    description='Networked load balancing by approximate consensus over ROS 2.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            # ROS 2 node executables (ros2 run lb_consensus <name>)
            'load_agent = lb_consensus.nodes.load_agent:main',
            'topology_manager = lb_consensus.nodes.topology_manager:main',
            'job_source = lb_consensus.nodes.job_source:main',
            'bag_recorder = lb_consensus.nodes.bag_recorder:main',
            'agent_host = lb_consensus.nodes.agent_host:main',
            'run_coordinator = lb_consensus.nodes.run_coordinator:main',
            'sleep_worker = lb_consensus.nodes.workers:sleep_main',
            'command_worker = lb_consensus.nodes.workers:command_main',
            'central_dispatcher = lb_consensus.nodes.central_dispatcher:main',
            # command-line tools
            'lb-demo-exchange = lb_consensus.cli.demo_exchange:main',
            'lb-theory = lb_consensus.cli.theory:main',
            'lb-sim = lb_consensus.cli.sim:main',
            'lb-launch = lb_consensus.cli.launch:main',
            'lb-faults = lb_consensus.cli.faults:main',
            'lb-paper = lb_consensus.cli.paper:main',
            'lb-bag = lb_consensus.cli.bag:main',
            'lb-analyze = lb_consensus.cli.analyze:main',
            'lb-param = lb_consensus.cli.param:main',
            'lb-top = lb_consensus.cli.top:main',
            'lb-submit = lb_consensus.cli.submit:main',
        ],
    },
)
