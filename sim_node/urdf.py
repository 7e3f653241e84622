"""A URDF of the planar vehicle, so that a ROS install turns the sim's ``state`` into ``/tf``.

The sim publishes ``sensor_msgs/JointState`` with the names ``p_x, p_y, theta`` (+ ``phi``):
the planar coordinates are joints of this model, so ``robot_state_publisher`` (remapped
``joint_states:=state``) publishes the whole tree ``world -> base_link (-> tail_link)``
with no code of ours (the launch files' ``robot_state_publisher:=true``). The tf2 message
package is not on PyPI, so the sim does not publish ``/tf`` itself; ``odom`` carries the
body's pose.

The mapping is SPEC.md section 6 (:mod:`sim_node.frames`): ``p_x`` along world x, ``p_y``
along world z, ``theta`` about -y (counter-clockwise with x to the right and z up), ``phi``
the tail's angle relative to the body about the same axis, 0 = hanging straight down. The
links between the joints are massless; the geometry is for viewers (a bar of 2 d with the
rotors at its ends, a tail rod of 2 d' whose centre is d' below the joint, as in
:mod:`sim_node.world`), and the inertials are the simulator's.
"""

from __future__ import annotations

from xml.sax.saxutils import quoteattr

from sim_node.params import VehicleParams
from sim_node.ros_messages import BODY_FRAME, TAIL_FRAME, WORLD_FRAME

_AXIS_MINUS_Y = "0 -1 0"  # theta and phi: counter-clockwise seen with x right, z up (frames.py)


def _link(name: str, body: str = "") -> str:
    return f"  <link name={quoteattr(name)}>{body}</link>\n"


def _joint(name: str, kind: str, parent: str, child: str, axis: str, limits: str = "") -> str:
    return (f"  <joint name={quoteattr(name)} type=\"{kind}\">\n"
            f"    <parent link={quoteattr(parent)}/>\n    <child link={quoteattr(child)}/>\n"
            f"    <origin xyz=\"0 0 0\" rpy=\"0 0 0\"/>\n    <axis xyz=\"{axis}\"/>\n{limits}  </joint>\n")


def _inertial(mass: float, iyy: float, z: float = 0.0) -> str:
    return (f"    <inertial><origin xyz=\"0 0 {z:g}\"/><mass value=\"{mass:g}\"/>"
            f"<inertia ixx=\"0\" ixy=\"0\" ixz=\"0\" iyy=\"{iyy:g}\" iyz=\"0\" izz=\"0\"/></inertial>\n  ")


def urdf(vehicle: VehicleParams) -> str:
    """The vehicle's URDF (a string: ``robot_state_publisher``'s ``robot_description``)."""
    d, dt = vehicle.half_span, vehicle.tail_com
    reach = 1000.0  # m: URDF wants limits on a prismatic joint; robot_state_publisher ignores them
    slide = f"    <limit lower=\"{-reach:g}\" upper=\"{reach:g}\" effort=\"1000\" velocity=\"1000\"/>\n"
    body_visual = (
        "\n    <visual><geometry><box size=\"" + f"{2 * d:g} 0.05 0.03" + "\"/></geometry></visual>\n"
        + "".join(f"    <visual><origin xyz=\"{x:g} 0 0.03\"/><geometry><cylinder radius=\"0.12\" length=\"0.01\"/>"
                  "</geometry></visual>\n" for x in (-d, d))
        + _inertial(vehicle.body_mass, vehicle.body_inertia))
    text = "<?xml version=\"1.0\"?>\n"
    text += f"<robot name=\"birotor{'_tail' if vehicle.tail else ''}\">\n"
    text += _link(WORLD_FRAME) + _link("p_x_link") + _link("p_y_link") + _link(BODY_FRAME, body_visual)
    text += _joint("p_x", "prismatic", WORLD_FRAME, "p_x_link", "1 0 0", slide)
    text += _joint("p_y", "prismatic", "p_x_link", "p_y_link", "0 0 1", slide)
    text += _joint("theta", "continuous", "p_y_link", BODY_FRAME, _AXIS_MINUS_Y)
    if vehicle.tail:
        tail_visual = (
            f"\n    <visual><origin xyz=\"0 0 {-dt:g}\"/><geometry><cylinder radius=\"0.015\" length=\"{2 * dt:g}\"/>"
            "</geometry></visual>\n" + _inertial(vehicle.tail_mass, vehicle.tail_inertia, -dt))
        text += _link(TAIL_FRAME, tail_visual)
        text += _joint("phi", "continuous", BODY_FRAME, TAIL_FRAME, _AXIS_MINUS_Y)
    return text + "</robot>\n"
