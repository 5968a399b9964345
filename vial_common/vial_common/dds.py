"""The stack's Fast DDS profile (config/fastdds_profile.xml): where it is, and the environment
that loads it into a process.

rmw_fastrtps_cpp reads ``FASTRTPS_DEFAULT_PROFILES_FILE`` when a process creates its first
participant, so the variable must be set before ``rclpy.init``: in the environment of every
node a tool starts (``vial_system``), or of the shell (``tools/env.sh``). A value the user set
is kept (their own profile may include ours).
"""

import os
import pathlib

PROFILE_ENV = 'FASTRTPS_DEFAULT_PROFILES_FILE'
PROFILE_NAME = 'fastdds_profile.xml'
_SOURCE_PROFILE = pathlib.Path(__file__).resolve().parents[1] / 'config' / PROFILE_NAME


def profile_path():
    """Return the profile's path: the source tree's, else the installed share's."""
    if _SOURCE_PROFILE.is_file():
        return str(_SOURCE_PROFILE)
    from ament_index_python.packages import get_package_share_directory
    return os.path.join(get_package_share_directory('vial_common'), 'config', PROFILE_NAME)


def with_profile(env):
    """Return ``env`` (a dict, changed in place) with the profile set unless one is set."""
    if not env.get(PROFILE_ENV):
        env[PROFILE_ENV] = profile_path()
    return env
