"""search_planner: the paper's bounded envelope search as a ROS 2 service.

``/search_planner/plan`` (vial_msgs/srv/PlanSearch) answers with the trial points of
``search.envelope_points`` around the request's target, in trial order, each with ``z`` of the
target and the envelope ``E`` that holds it. A request with ``spacing`` 0 or an empty
``strategy`` gets the node's defaults (``default_spacing``, ``default_strategy``). Bad input
(NaN or infinity, negative bounds, a negative spacing, an unknown strategy, a negative
``max_points``) is answered with ``success: false`` and the reason, and logged; the planner
never dies on a request.
"""

import math

from rclpy.exceptions import ParameterException
from rclpy.node import Node

from geometry_msgs.msg import Point
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from vial_common.node_main import run_node
from vial_common.threaded_clock import take_clock_in_a_thread
from vial_msgs.srv import PlanSearch

from vial_insertion.search import envelope_points, PAPER_SPACING, STRATEGIES


class SearchPlanner(Node):
    """Serves the trial points of the search after a descent stopped on the rack's rim."""

    def __init__(self):
        """Declare and check the defaults, then serve.

        Raises:
            ValueError: on a bad default, naming the parameter.

        """
        super().__init__('search_planner')
        take_clock_in_a_thread(self)    # /clock without an executor round a message
        try:
            self.declare_parameter('default_spacing', PAPER_SPACING, ParameterDescriptor(
                description='search spacing S used when a request gives 0 [m]; the paper '
                            'uses 2.5 mm',
                floating_point_range=[FloatingPointRange(from_value=0.0, to_value=0.1)],
                read_only=True))
            self.declare_parameter('default_strategy', 'envelope', ParameterDescriptor(
                description='strategy used when a request gives none: one of '
                            f'{", ".join(sorted(STRATEGIES))} (envelope is the paper)',
                read_only=True))
        except ParameterException as e:
            raise ValueError(e.args[0] if e.args else str(e)) from None
        self._spacing = float(self.get_parameter('default_spacing').value)
        self._strategy = self.get_parameter('default_strategy').value
        if not self._spacing > 0.0:
            raise ValueError(f'default_spacing must be > 0 m, got {self._spacing!r}')
        if self._strategy not in STRATEGIES:
            raise ValueError(f'default_strategy {self._strategy!r} is unknown; known: '
                             f'{sorted(STRATEGIES)}')
        self.create_service(PlanSearch, '/search_planner/plan', self._on_plan)
        self.get_logger().info(
            f'serving /search_planner/plan: default spacing {1000 * self._spacing:g} mm, '
            f"default strategy '{self._strategy}'")

    def _on_plan(self, request, response):
        try:
            points, spacing, strategy = self._plan(request)
        except ValueError as e:
            return self._refuse(response, str(e))
        except Exception as e:  # noqa: B902 - one bad request must not take the planner down
            self.get_logger().error(f'plan failed on {request!r}: {e!r}')
            return self._refuse(response, f'internal error: {e!r}')
        z = request.target.z
        response.points = [Point(x=p.x, y=p.y, z=z) for p in points]
        response.envelope = [p.envelope for p in points]
        response.success = True
        response.message = (
            f'{len(points)} points, envelopes up to '
            f'{max(response.envelope, default=0)}, spacing {1000 * spacing:g} mm, '
            f"strategy '{strategy}'")
        t = request.target
        self.get_logger().info(
            f'plan around ({t.x:.4f}, {t.y:.4f}) within {request.bound_width:.4f} x '
            f'{request.bound_height:.4f} m, {len(request.tried)} tried: {response.message}')
        return response

    def _plan(self, request):
        """Return (points, spacing, strategy) for a request; ValueError names bad input."""
        if not math.isfinite(request.target.z):
            raise ValueError(f'target z must be finite, got {request.target.z!r}')
        spacing = request.spacing
        if math.isnan(spacing) or spacing < 0.0:
            raise ValueError(f'spacing must be > 0 m, or 0 for the default '
                             f'{self._spacing:g} m; got {spacing!r}')
        if spacing == 0.0:
            spacing = self._spacing
        strategy = request.strategy or self._strategy
        points = envelope_points(
            (request.target.x, request.target.y), spacing,
            (request.bound_width, request.bound_height),
            tried=[(p.x, p.y) for p in request.tried], max_points=request.max_points,
            strategy=strategy)
        return points, spacing, strategy

    def _refuse(self, response, reason):
        response.success = False
        response.message = reason
        response.points = []
        response.envelope = []
        self.get_logger().warn(f'plan refused: {reason}')
        return response


def main(args=None):
    """Run the search planner until Ctrl-C (vial_common.node_main, as every node of the stack).

    It spun with ``rclpy.spin`` and caught only KeyboardInterrupt: a Ctrl-C that shut the
    context down while the executor took a message raised RuntimeError from rclpy's binding
    instead, and the node exited 1 after a clean stop (seen in a fresh clone's test_system
    under load). run_node treats an exception after the shutdown as the shutdown.
    """
    run_node(SearchPlanner, 'search_planner', ValueError, num_threads=1, args=args)


if __name__ == '__main__':
    main()
