"""
Launch skeleton_ingest, recognizer and estimator with the YAML parameters in config/.

    ros2 launch ocr_nodes ocr.launch.py bag_root:=/data/bags
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    """Return the three nodes, each with its parameters file."""
    config = os.path.join(get_package_share_directory('ocr_nodes'), 'config')
    bag_root = LaunchConfiguration('bag_root')
    skeleton = LaunchConfiguration('skeleton_topic')
    return LaunchDescription([
        DeclareLaunchArgument('bag_root', default_value=os.getcwd(),
                              description='directory the estimator may read bags from'),
        DeclareLaunchArgument('skeleton_topic', default_value='skeleton',
                              description='Skeleton3D input topic'),
        Node(package='ocr_nodes', executable='skeleton_ingest', name='skeleton_ingest',
             parameters=[os.path.join(config, 'skeleton_ingest.yaml')],
             remappings=[('skeleton', skeleton)]),
        Node(package='ocr_nodes', executable='recognizer', name='recognizer',
             parameters=[os.path.join(config, 'recognizer.yaml')],
             remappings=[('skeleton', skeleton)]),
        Node(package='ocr_nodes', executable='estimator', name='estimator',
             parameters=[os.path.join(config, 'estimator.yaml'), {'bag_root': bag_root}]),
    ])
