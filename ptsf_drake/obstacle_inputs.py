"""What the filters' LeafSystems share about their obstacles.

:class:`ObstacleInputs` is a mixin of ``SafetyFilter`` and
``VelocitySafetyFilter``: each obstacle's geometry as a numeric parameter of
the context (read and written by name), each moving obstacle's
``"<name>_motion"`` input port, each point cloud's ``"<name>_point_cloud"``
and ``"<name>_cloud_time"`` input ports and ``"<name>_cloud_status"`` output
(``barriers/point_cloud.py``), and the cache entry ``obstacle_rows`` that
binds the rows to a context's parameters (rebuilt only when they changed).
"""

import copy
import math
from collections.abc import Callable, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.perception import PointCloud
from pydrake.systems.framework import (
    BasicVector,
    Context,
    InputPort,
    OutputPort,
    ValueProducer,
)

from ptsf_drake.barriers.blocks import RowSet
from ptsf_drake.barriers.point_cloud import (
    CloudRows,
    CloudStatus,
    PointCloudObstacle,
)
from ptsf_drake.errors import ConfigurationError, NonFiniteSignalError


class ObstacleInputs:
    """Obstacle parameters, motion ports and the bound rows of a filter.

    The LeafSystem calls :meth:`_DeclareObstacleInputs` in its constructor.
    """

    def _DeclareObstacleInputs(
        self,
        barriers: Sequence,
        built_rows: RowSet,
        input_sizes: dict[str, int],
        bind: Callable[[list], RowSet],
    ) -> None:
        """Declares the parameters, the motion ports and ``obstacle_rows``.

        Args:
            barriers: the filter's rows, in order.
            built_rows: the rows bound as built (the cache's first value).
            input_sizes: the size of each moving obstacle's motion input.
            bind: binds a list of rows into a ``RowSet``.
        """
        self._obstacle_rows = list(barriers)
        self._built_rows = built_rows
        self._bind_rows = bind
        self._parameter_index: dict[int, int] = {}
        self._built_parameters: dict[int, np.ndarray] = {}
        for i, item in enumerate(self._obstacle_rows):
            vector = _parameters_of(item)
            if vector.size:
                self._built_parameters[i] = vector
                self._parameter_index[i] = self.DeclareNumericParameter(
                    BasicVector(vector)
                )
        self._motion_ports: list[tuple[str, InputPort]] = []
        for name, size in input_sizes.items():
            if self.HasInputPort(name):
                raise ConfigurationError(
                    f"a barrier's input port {name!r} clashes with the filter's "
                    "own port of that name; rename the obstacle"
                )
            self._motion_ports.append((name, self.DeclareVectorInputPort(name, size)))
        self._DeclareCloudPorts()
        self._rows = self.DeclareCacheEntry(
            "obstacle_rows",
            ValueProducer(
                allocate=lambda: AbstractValue.Make(copy.deepcopy(self._built_rows)),
                calc=self._CalcObstacleRows,
            ),
            {self.all_parameters_ticket()},
        )

    def _DeclareCloudPorts(self) -> None:
        """Per point cloud: its cloud and time input ports, its status output."""
        clouds: dict[str, PointCloudObstacle] = {}
        for item in self._obstacle_rows:
            cloud = getattr(item, "cloud", None)
            if (
                isinstance(cloud, PointCloudObstacle)
                and clouds.setdefault(cloud.name, cloud) != cloud
            ):
                raise ConfigurationError(
                    f"two point clouds are named {cloud.name!r}; name each "
                    "PointCloudObstacle differently"
                )
        self._cloud_ports: dict[str, tuple[InputPort, InputPort, OutputPort]] = {}
        size = len(CloudStatus().as_vector())
        for name, cloud in clouds.items():
            for port in (cloud.cloud_port, cloud.time_port):
                if self.HasInputPort(port):
                    raise ConfigurationError(
                        f"a point cloud's input port {port!r} clashes with "
                        "another port of that name; rename the cloud"
                    )
            self._cloud_ports[name] = (
                self.DeclareAbstractInputPort(
                    cloud.cloud_port, AbstractValue.Make(PointCloud(0))
                ),
                self.DeclareVectorInputPort(cloud.time_port, 1),
                self.DeclareVectorOutputPort(
                    f"{name}_cloud_status",
                    size,
                    lambda context, out, name=name: out.SetFromVector(
                        self.GetCloudStatus(context, name).as_vector()
                    ),
                    {self.all_state_ticket()},
                ),
            )

    def get_point_cloud_input_port(self, name: str) -> InputPort:
        """The ``PointCloud`` input of point cloud ``name``."""
        return self._cloud(name)[0]

    def get_cloud_time_input_port(self, name: str) -> InputPort:
        """The capture time (1) of cloud ``name`` (optional: without it a
        cloud is new when its points change, and never stale)."""
        return self._cloud(name)[1]

    def get_cloud_status_output_port(self, name: str) -> OutputPort:
        """:class:`~ptsf_drake.barriers.point_cloud.CloudStatus` of cloud
        ``name`` as a vector (its fields in order), after the last tick."""
        return self._cloud(name)[2]

    def GetCloudStatus(self, context: Context, name: str) -> CloudStatus:
        """What the last tick did with cloud ``name`` (a copy)."""
        self._cloud(name)
        block = self._CloudBlocks(self._rows.Eval(context))[name]
        return copy.copy(block.status)

    def GetCloudRowPoints(self, context: Context, name: str) -> np.ndarray:
        """The centres (M, 3, world frame) of cloud ``name`` in rows at the
        last tick (a point in rows of several control points repeats)."""
        self._cloud(name)
        return self._CloudBlocks(self._rows.Eval(context))[name].row_centres.copy()

    def _cloud(self, name):
        if name not in self._cloud_ports:
            raise ConfigurationError(
                f"{name!r} is not a point cloud of this filter; its clouds: "
                f"{', '.join(self._cloud_ports) or 'none'}"
            )
        return self._cloud_ports[name]

    @staticmethod
    def _CloudBlocks(rows: RowSet) -> dict[str, CloudRows]:
        found = getattr(rows, "_cloud_blocks", None)
        if found is None:
            found = rows._cloud_blocks = {
                b.cloud.name: b for b in rows.blocks if isinstance(b, CloudRows)
            }
        return found

    def get_motion_input_port(self, name: str) -> InputPort:
        """The input port of moving obstacle ``name`` (``"<name>_motion"``; the
        port's own name is accepted too)."""
        for port_name, port in self._motion_ports:
            if name in (port_name, port_name.removesuffix("_motion")):
                return port
        names = [p.removesuffix("_motion") for p, _ in self._motion_ports]
        raise ConfigurationError(
            f"{name!r} is not a moving obstacle of this filter; its moving "
            f"obstacles: {', '.join(names) or 'none'}"
        )

    def obstacle_names(self) -> list[str]:
        """The obstacles whose geometry is a context parameter, in row order."""
        out = []
        for i in self._parameter_index:
            name = self._obstacle_rows[i].barrier.name
            if name not in out:
                out.append(name)
        return out

    def GetObstacleParameters(self, context: Context, name: str) -> dict:
        """``{field: value}`` of obstacle ``name`` in ``context`` (the filter's
        own context: ``GetMyContextFromRoot(root_context)``).

        ``name`` is an obstacle's name (its rows must agree) or a row's label.
        """
        self.ValidateContext(context)
        rows = self._rows_of_obstacle(name)
        values = [self._parameter_vector(context, i) for i in rows]
        if any(not np.array_equal(values[0], v) for v in values[1:]):
            labels = ", ".join(self._obstacle_rows[i].label for i in rows)
            raise ConfigurationError(
                f"the rows of obstacle {name!r} ({labels}) hold different "
                "geometry; name one row by its label"
            )
        return self._obstacle_rows[rows[0]].barrier.geometry(values[0])

    def SetObstacleParameters(self, context: Context, name: str, **geometry) -> None:
        """Sets fields of obstacle ``name``'s geometry in ``context``.

        Args:
            context: the filter's own context (from a diagram's:
                ``safety_filter.GetMyMutableContextFromRoot(root_context)``).
            name: an obstacle's name (every row of that obstacle is set) or a
                row's label (that row only).
            geometry: the fields to change, of the shape's
                :meth:`~ptsf_drake.barriers.Barrier.parameter_layout` (e.g.
                ``center_m=[0.7, -0.4, 0.2], radius_m=0.12`` for a sphere);
                the others keep their values in ``context``.

        Raises:
            ConfigurationError: no such obstacle, an unknown field, or a value
                out of range for the shape (naming the obstacle and the value);
                then nothing is changed.
        """
        self.ValidateContext(context)
        updates = []
        for i in self._rows_of_obstacle(name):
            shape = self._obstacle_rows[i].barrier
            current = shape.geometry(self._parameter_vector(context, i))
            unknown = [k for k in geometry if k not in current]
            if unknown:
                raise ConfigurationError(
                    f"obstacle {name!r} ({type(shape).__name__}) has no parameter "
                    f"{', '.join(unknown)}; its parameters: {', '.join(current)}"
                )
            vector = shape.parameter_vector({**current, **geometry})
            shape.with_parameters(vector)  # validates; raises naming the value
            updates.append((self._parameter_index[i], vector))
        for index, vector in updates:
            context.get_mutable_numeric_parameter(index).SetFromVector(vector)

    def _rows_of_obstacle(self, name: str) -> list[int]:
        rows = [
            i
            for i in self._parameter_index
            if name
            in (self._obstacle_rows[i].barrier.name, self._obstacle_rows[i].label)
        ]
        if not rows:
            raise ConfigurationError(
                f"{name!r} is not an obstacle with parameters of this filter; "
                f"its obstacles: {', '.join(self.obstacle_names()) or 'none'}"
            )
        return rows

    def _parameter_vector(self, context, row: int) -> np.ndarray:
        index = self._parameter_index[row]
        return np.array(context.get_numeric_parameter(index).get_value())

    def _CheckMotionConnected(self, context) -> None:
        """Raises naming the first moving obstacle's (or cloud's) input left
        unconnected."""
        for name, (port, _, _) in self._cloud_ports.items():
            if not port.HasValue(context):
                raise ConfigurationError(
                    f"{type(self).__name__}: input port {port.get_name()!r} is "
                    f"not connected; connect cloud {name!r}'s PointCloud, e.g. "
                    "DepthImageToPointCloud's point_cloud output"
                )
        for name, port in self._motion_ports:
            if not port.HasValue(context):
                raise ConfigurationError(
                    f"{type(self).__name__}: input port {name!r} is not "
                    "connected; connect the obstacle's (c, cdot, cddot), e.g. "
                    "TrajectorySource(trajectory, output_derivative_order=2)"
                )

    def _EvalRows(self, context) -> RowSet:
        """The rows of ``context`` (bound to its parameters), with the motion
        inputs of its moving obstacles copied in; raises if one is not finite."""
        rows = self._rows.Eval(context)
        for name, port in self._motion_ports:
            value = port.Eval(context)
            if not math.isfinite(value.sum()):
                raise NonFiniteSignalError(
                    f"{type(self).__name__}: input port '{name}' holds non-finite "
                    f"values {value.tolist()} at t={context.get_time():g} s"
                )
            rows.inputs[name][:] = value
        if self._cloud_ports:
            blocks = self._CloudBlocks(rows)
            now = context.get_time()
            for name, (port, time_port, _) in self._cloud_ports.items():
                cloud = port.Eval(context)
                if not cloud.has_xyzs():
                    raise ConfigurationError(
                        f"{type(self).__name__}: input port {port.get_name()!r} "
                        "holds a PointCloud without xyz fields"
                    )
                stamp = None
                if time_port.HasValue(context):
                    stamp = float(time_port.Eval(context)[0])
                    if not math.isfinite(stamp):
                        raise NonFiniteSignalError(
                            f"{type(self).__name__}: input port "
                            f"'{time_port.get_name()}' holds {stamp} at t={now:g} s"
                        )
                blocks[name].Offer(cloud, stamp, now)
        return rows

    def _CalcObstacleRows(self, context, value: AbstractValue) -> None:
        """The cache entry ``obstacle_rows``: every row bound to the context's
        parameters (a row with its parameters as built keeps the built one)."""
        items = list(self._obstacle_rows)
        for i, index in self._parameter_index.items():
            vector = context.get_numeric_parameter(index).get_value()
            if not np.array_equal(vector, self._built_parameters[i]):
                items[i] = self._obstacle_rows[i].with_parameters(vector)
        current = value.get_value()
        if all(a is b for a, b in zip(current.items, items, strict=True)):
            return
        value.set_value(self._bind_rows(items))


def _parameters_of(item) -> np.ndarray:
    """A row's obstacle geometry vector (empty: none, or not a shape's row)."""
    parameters = getattr(item, "parameters", None)
    if not callable(parameters):
        return np.zeros(0)
    return np.asarray(parameters(), dtype=float).reshape(-1)
