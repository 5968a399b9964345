from setuptools import find_packages, setup

package_name = 'vial_common'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', ['config/fastdds_profile.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='Vial insertion developers',
    maintainer_email='dev@vial-insertion.invalid',
    description='Small rclpy helpers shared by the nodes of the vial insertion stack.',
    license='Apache-2.0',
)
