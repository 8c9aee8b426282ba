from setuptools import find_packages, setup

package_name = 'metastable_node_common'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='metastable developers',
    maintainer_email='metastable@example.com',
    description="Process runtime shared by the metastable ROS 2 nodes: signals, executor choice, spin loop, main().",
    license='Apache-2.0',
)
