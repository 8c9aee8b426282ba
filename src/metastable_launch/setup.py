# Copyright 2026 metastable developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

from glob import glob

from setuptools import find_packages, setup

package_name = 'metastable_launch'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    # the launch description and its default parameters: package data (metastable-walk reads
    # them from the package) and, for ros2 launch, share/metastable_launch/{launch,config}
    package_data={package_name: ['launch/*.launch.yaml', 'config/*.yaml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/launch', glob(package_name + '/launch/*.launch.yaml')),
        ('share/' + package_name + '/config', glob(package_name + '/config/*.yaml')),
    ],
    # The metastable library, rclpy and the message packages come from the project's venv
    # (scripts/setup.sh installs them); they are not PyPI names of these projects.
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='metastable developers',
    maintainer_email='metastable@example.com',
    description=("Runner and MCAP recorder of metastable's ROS 2 stack: starts the terrain, "
                 'simulator and policy nodes, records the step loop to a rosbag2 (MCAP) '
                 'directory and prints a summary.'),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'metastable-walk = metastable_launch.runner:main',
            'metastable-record = metastable_launch.recorder:main',
        ],
    },
)
