"""ament_python package ocr_nodes (see package.xml)."""
from glob import glob
import os

from setuptools import find_packages, setup

package_name = 'ocr_nodes'


def bag_files():
    """Return data_files entries installing every bundled bag directory."""
    entries = []
    for root, _, files in os.walk('bags'):
        if files:
            entries.append((os.path.join('share', package_name, root),
                            [os.path.join(root, f) for f in sorted(files)]))
    return entries


setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*')),
        ('share/' + package_name + '/launch', glob('launch/*.py')),
    ] + bag_files(),
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='ocr_nodes maintainers',
    maintainer_email='maintainers@ocr-nodes.org',
    description='Optimal-control recognition of human arm actions (ROS 2 Jazzy).',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'skeleton_ingest = ocr_nodes.ros.skeleton_ingest_node:main',
            'recognizer = ocr_nodes.ros.recognizer_node:main',
            'estimator = ocr_nodes.ros.estimator_node:main',
            'bag_player = ocr_nodes.ros.bag_player_node:main',
            'ocr = ocr_nodes.cli:main',
        ],
    },
)
