import glob
import os

from setuptools import find_packages, setup

package_name = 'vial_perception'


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
        'Rack detection: circular Hough transform candidates filtered by a CNN, target '
        'choice, projection to base_link and search bounds.'
    ),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'rack_detector = vial_perception.rack_detector:main',
            'vial_calibrate_hand_eye = vial_perception.calibrate_hand_eye:main',
            'realsense_camera = vial_perception.realsense_camera:main',
            'build_dataset = vial_perception.build_dataset:main',
            'label_frames = vial_perception.label_frames:main',
            'train_classifier = vial_perception.train:main',
            'evaluate_detector = vial_perception.evaluate:main',
        ],
    },
)
