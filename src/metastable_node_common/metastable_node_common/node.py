# Copyright 2026 metastable developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
What every node of the step loop shares: stamp keys, parameter declarations, error reports.

:class:`LoopNode` is the base class of ``terrain_node``, ``biped_sim_node`` and
``switching_policy_node``; :func:`stamp_key` is the join key of a step's messages.
"""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from metastable.online import join_ns, names
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node

from .loop import qos_profile


def stamp_key(header) -> int:
    """
    Return a header's stamp as integer nanoseconds [ns]: the join key of one step's messages.

    Parameters
    ----------
    header : std_msgs.msg.Header
        Header of a step-loop message (its stamp is the sim time of the step's pre-impact state).

    Returns
    -------
    int
        ``sec * 10**9 + nanosec``.

    """
    return join_ns(header.stamp.sec, header.stamp.nanosec)


def descriptor(
    description: str, *, float_range=None, int_range=None, read_only: bool = True
) -> ParameterDescriptor:
    """
    Return a ParameterDescriptor with a description and an optional range.

    Parameters
    ----------
    description : str
        What the parameter means, with its unit.
    float_range : tuple of float, optional
        ``(from, to)`` of a floating-point parameter (step 0: any value in between).
    int_range : tuple of int, optional
        ``(from, to)`` of an integer parameter (step 1).
    read_only : bool
        Whether the parameter is fixed once the node runs.

    Returns
    -------
    rcl_interfaces.msg.ParameterDescriptor

    """
    kw = dict(description=description, read_only=read_only)
    if float_range is not None:
        kw['floating_point_range'] = [
            FloatingPointRange(
                from_value=float(float_range[0]), to_value=float(float_range[1]), step=0.0
            )
        ]
    if int_range is not None:
        kw['integer_range'] = [
            IntegerRange(from_value=int(int_range[0]), to_value=int(int_range[1]), step=1)
        ]
    return ParameterDescriptor(**kw)


class LoopNode(Node):
    """
    A node of the step loop: declares described parameters and reports bad input.

    Parameters
    ----------
    name : str
        Node name (also the ``hardware_id`` and the prefix of its diagnostics).
    **kwargs
        Passed on to ``rclpy.node.Node`` (parameter overrides, ``cli_args`` ...).

    Attributes
    ----------
    errors : int
        Inputs rejected so far (each reported by :meth:`_error`).
    pub_diag : rclpy.publisher.Publisher
        The node's /diagnostics publisher.

    """

    def __init__(self, name: str, **kwargs):
        super().__init__(name, **kwargs)
        self.errors = 0
        self.pub_diag = self.create_publisher(
            DiagnosticArray, names.DIAGNOSTICS, qos_profile('diagnostics')
        )

    def declare(
        self,
        name: str,
        default,
        description: str,
        *,
        float_range=None,
        int_range=None,
        read_only: bool = True,
    ):
        """Declare a parameter with its description and range (see :func:`descriptor`)."""
        return self.declare_parameter(
            name,
            default,
            descriptor(
                description, float_range=float_range, int_range=int_range, read_only=read_only
            ),
        )

    def _error(self, text: str, header=None) -> None:
        """
        Log an input error and publish it on /diagnostics (level ERROR, the step's stamp).

        Parameters
        ----------
        text : str
            What was wrong and what the node did about it.
        header : std_msgs.msg.Header, optional
            Header of the offending message: its frame and stamp [ns] go into the status values.

        """
        self.errors += 1
        self.get_logger().error(text)
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        st = DiagnosticStatus(
            level=DiagnosticStatus.ERROR,
            name=f'{self.get_name()}: input',
            message=text,
            hardware_id=self.get_name(),
        )
        if header is not None:
            st.values = [
                KeyValue(key='frame_id', value=str(header.frame_id)),
                KeyValue(key='stamp_ns', value=str(stamp_key(header))),
            ]
        arr.status = [st]
        try:
            self.pub_diag.publish(arr)
        except Exception:  # noqa: BLE001 - the context is shutting down: the log line remains
            if self.context.ok():
                raise
