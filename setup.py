"""Setup script of the skidsync_ros ament_python package."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE_NAME = 'skidsync_ros'

CONSOLE_SCRIPTS = [
    'offline = skidsync_ros.tools.offline:console_main',
    'coordinator = skidsync_ros.nodes.coordinator:main',
    'tracker = skidsync_ros.nodes.tracker:main',
    'simulation = skidsync_ros.nodes.simulation:main',
    'monitor = skidsync_ros.nodes.monitor:main',
    'experiment = skidsync_ros.tools.experiment.cli:console_main',
    'rosutil = skidsync_ros.tools.rosutil:console_main',
]

setup(
    name=PACKAGE_NAME,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'benchmarks']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE_NAME]),
        ('share/' + PACKAGE_NAME, ['package.xml', 'LICENSE']),
        ('share/' + PACKAGE_NAME + '/config', glob('config/*.yaml')),
        ('share/' + PACKAGE_NAME + '/config/examples', glob('config/examples/*.yaml')),
        ('share/' + PACKAGE_NAME + '/launch', glob('launch/*.launch.py')),
        ('share/' + PACKAGE_NAME + '/rviz', glob('rviz/*.rviz')),
    ],
    python_requires='>=3.10',
    install_requires=[
        'setuptools',
        'numpy>=1.26',
        'scipy>=1.11',
        'PyYAML>=6.0',
        'cvxpy>=1.5',
        'clarabel>=0.9',
        'matplotlib>=3.6',
        'rosbags>=0.10',
    ],
    extras_require={
        # On a real Jazzy machine rclpy and the messages come from apt (rosdep keys in
        # package.xml). On a machine without ROS, these PyPI wheels provide them.
        'ros': [
            'ros-jazzy-rclpy[fastrtps]==7.1.6',
            'ros-jazzy-common-interfaces==5.3.6',
        ],
        'test': [
            'pytest>=8',
            'hypothesis>=6.100',
            'flake8>=7',
            'pydocstyle>=6.3',
        ],
    },
    zip_safe=True,
    maintainer='skidsync_ros maintainers',
    maintainer_email='skidsync@example.com',
    description='Departure synchronisation of skid-steered robot fleets (ROS 2 Jazzy).',
    license='Apache-2.0',
    entry_points={'console_scripts': CONSOLE_SCRIPTS},
)
