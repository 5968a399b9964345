"""Asking a software-triggered camera for its next frame (``std_srvs/Trigger``).

The simulated wrist camera (``ur5_bridge`` with ``camera_trigger`` true, as ``vial_system``
starts it) renders only the frames a reader asks for through ``/camera/trigger``: a
640x480 render costs the simulation about 38 ms of CPU, and the rack detector needs a few
frames a trial. A streaming camera (the RealSense driver, the bridge with ``camera_trigger``
false) serves no such service, and then nothing is asked: the reader takes the stream.

A reader waiting for a frame calls ``request`` on every look: the first call asks, and while
no frame comes, the request is repeated once a ``period`` of wall time (each request renders
one due frame; a frame stamped no later than what the reader waits for is taken as asked and
the reader asks again). The answer is not waited for: the frame is the answer.
"""

import time

from rclpy.exceptions import NameValidationException
from std_srvs.srv import Trigger

DEFAULT_SERVICE = '/camera/trigger'
DEFAULT_PERIOD = 0.1    # [s wall] between two requests for one awaited frame


class CameraTrigger:
    """A client of a camera's trigger service that never blocks the reader."""

    def __init__(self, node, service=DEFAULT_SERVICE, period=DEFAULT_PERIOD,
                 clock=time.monotonic):
        """``service``: the trigger service; '' asks nothing (a streaming camera only).

        Raises:
            ValueError: ``period`` not > 0, or ``service`` not a valid service name.

        """
        if not period > 0.0:
            raise ValueError(f'period must be > 0 s, got {period!r}')
        try:
            self._client = node.create_client(Trigger, service) if service else None
        except NameValidationException as e:    # a start error of the reader, not a traceback
            raise ValueError(f'camera trigger service {service!r} is not a valid service '
                             f'name: {e}') from None
        self._period = float(period)
        self._clock = clock
        self._last = None
        self.requests = 0       # requests sent (for tests and diagnostics)

    @property
    def service(self):
        """The trigger service's name, or None when nothing is asked."""
        return None if self._client is None else self._client.srv_name

    def start(self):
        """A new frame is awaited: the next ``request`` asks at once."""
        self._last = None

    def request(self):
        """Ask for the next frame unless asked within the period; True when asked now.

        Nothing is asked while no camera serves the trigger (a streaming camera).
        """
        if self._client is None or not self._client.service_is_ready():
            return False
        now = self._clock()
        if self._last is not None and now - self._last < self._period:
            return False
        self._last = now
        self._client.call_async(Trigger.Request())
        self.requests += 1
        return True
