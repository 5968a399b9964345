import glob
import os

from setuptools import find_packages, setup

package_name = 'vial_insertion'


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
        'Force monitor, search planner and orchestrator of the vial insertion workflow; '
        'system runner, campaign and evaluation tools.'
    ),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'force_monitor = vial_insertion.force_monitor:main',
            'search_planner = vial_insertion.search_planner:main',
            'orchestrator = vial_insertion.orchestrator:main',
            'vial_system = vial_insertion.system:main',
            'vial_trials = vial_insertion.trials:main',
            'vial_recorder = vial_insertion.recorder:main',
            'vial_campaign = vial_insertion.campaign:main',
            'vial_evaluate = vial_insertion.evaluate:main',
            'vial_calibrate_tactile = vial_insertion.tactile_calibration:main',
        ],
    },
)
