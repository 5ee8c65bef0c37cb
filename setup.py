"""ament_python package setup for busenergy_ros.

The same ``setup.py`` serves ``colcon build`` on a ROS 2 Jazzy install (executables land in
``lib/busenergy_ros/`` through ``setup.cfg``, as ``ros2 run`` expects) and a plain
``pip install`` (console scripts in ``bin/``; data files under ``share/busenergy_ros``).
"""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'busenergy_ros'

TOOLS = {
    'estimator': 'busenergy_ros.node.estimator_node:main',
    'replay': 'busenergy_ros.tools.replay:main',
    'diagnose': 'busenergy_ros.tools.diagnose:main',
    'fit_coastdown': 'busenergy_ros.tools.fit_coastdown:main',
    'fit_loss_map': 'busenergy_ros.tools.fit_loss_map:main',
    'fleet': 'busenergy_ros.tools.fleet:main',
    'learn_route': 'busenergy_ros.tools.learn_route:main',
}

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'bench']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', sorted(glob('config/*'))),
        ('share/' + PACKAGE + '/launch', sorted(glob('launch/*.py'))),
    ],
    install_requires=['setuptools', 'numpy', 'scipy', 'pyyaml', 'rosbags', 'dask[distributed]',
                      'pyarrow'],
    zip_safe=True,
    maintainer='busenergy_ros maintainers',
    maintainer_email='maintainers@busenergy-ros.example.org',
    description='Physics-based powertrain energy prediction for battery-electric city buses.',
    license='Apache-2.0',
    extras_require={'test': ['pytest', 'hypothesis']},
    entry_points={'console_scripts': [f'{name} = {target}' for name, target in TOOLS.items()]},
)
