"""An rclpy ActionClient without the lost-response race of the Jazzy wheels (rclpy 7.1.x).

``ActionClient.send_goal_async`` sends the request first and only then files the future under
the request's sequence number (``_pending_goal_requests``); ``_get_result_async`` and
``_cancel_goal_async`` do the same. With a multi-threaded executor the response can be taken
and executed by another thread in between: rclpy then logs "Ignoring unexpected goal
response. There may be more than one action server" and the caller's future never completes,
although the server accepted the goal and runs it. Seen here once in about 700 moves of a
campaign: the orchestrator waited 30 s for a goal response the bridge had sent at once, and the
trial ended with 'timeout'. (rclpy's service ``Client`` files its future under a lock; the
action client of this release does not.)

``SafeActionClient`` takes one lock around each send-and-file and around ``take_data`` (where
the executor takes responses from the middleware), so a response is only taken once its
future is filed. Everything else is rclpy's.
"""

import threading

from rclpy.action import ActionClient


class SafeActionClient(ActionClient):
    """``rclpy.action.ActionClient`` whose responses cannot overtake their futures."""

    def __init__(self, *args, **kwargs):
        """Take the arguments of ``rclpy.action.ActionClient``."""
        self._filing_lock = threading.RLock()
        super().__init__(*args, **kwargs)

    def take_data(self):
        """Take ready responses, never while a request is being sent and filed."""
        with self._filing_lock:
            return super().take_data()

    def send_goal_async(self, goal, feedback_callback=None, goal_uuid=None):
        """Send a goal; its future is filed before its response can be taken."""
        with self._filing_lock:
            return super().send_goal_async(goal, feedback_callback, goal_uuid)

    def _get_result_async(self, goal_handle):
        with self._filing_lock:
            return super()._get_result_async(goal_handle)

    def _cancel_goal_async(self, goal_handle):
        with self._filing_lock:
            return super()._cancel_goal_async(goal_handle)
