# Source this file (bash) to get the workspace's ROS 2 shell: the venv, the ament prefix that
# the ROS 2 wheels install at the venv root, headless rendering, and colcon's install/ overlay.
_vial_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
. "$_vial_root/.venv/bin/activate"
# Hermetic: the venv is the only underlay, so a build never chains to another workspace
# that happened to be sourced in this shell.
export AMENT_PREFIX_PATH="${VIRTUAL_ENV}"
export CMAKE_PREFIX_PATH="${VIRTUAL_ENV}"
unset COLCON_PREFIX_PATH
export MUJOCO_GL="${MUJOCO_GL:-egl}"
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
# The stack's Fast DDS profile (see the file: reliable repairs in 50 ms, not 3 s), for every
# process started from this shell: ros2 run, the tools, the tests.
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$_vial_root/vial_common/config/fastdds_profile.xml}"
if [ -f "$_vial_root/install/setup.bash" ]; then
  # shellcheck disable=SC1091
  . "$_vial_root/install/setup.bash"
fi
unset _vial_root
