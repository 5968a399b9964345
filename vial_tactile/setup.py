import glob
import os

from setuptools import find_packages, setup

package_name = 'vial_tactile'


def share_tree(*folders):
    """Install every file under the given folders into share/<package>/, keeping the layout."""
    entries = {}
    for folder in folders:
        for path in glob.glob(os.path.join(folder, '**', '*'), recursive=True):
            if os.path.isfile(path):
                target = os.path.join('share', package_name, os.path.dirname(path))
                entries.setdefault(target, []).append(path)
    return sorted(entries.items())


setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ] + share_tree('config', 'models', 'launch', 'weights'),
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='Vial insertion developers',
    maintainer_email='dev@vial-insertion.invalid',
    description=(
        'DIGIT contact tracker: reference-difference contact regions, centroid and '
        'deviation, tactile-physical calibration.'
    ),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'digit_tracker = vial_tactile.digit_tracker:main',
            'digit_driver = vial_tactile.digit_driver:main',
        ],
    },
)
