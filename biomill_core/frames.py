"""Coordinate frames as types.

A frame is a class used only as a type tag. ``Points[Mi]`` and ``Points[R]`` are different
types, so applying ``Transform[Pri, Mi]`` to points in ``{R}`` is a mypy error, and the frame
is also checked at run time for callers that bypass the type checker.
"""

from __future__ import annotations

from typing import ClassVar, TypeVar


class Frame:
    """Base of all frame tags. Never instantiated."""

    symbol: ClassVar[str] = "?"

    def __init__(self) -> None:  # pragma: no cover - tags are types, not objects
        raise TypeError("frames are type tags and are never instantiated")


class Pri(Frame):
    """{Pri}: the generic anatomical prior's frame (the atlas's RAS millimetres)."""

    symbol = "Pri"


class Mi(Frame):
    """{Mi}: the microscopic stereo camera system's frame: the left camera's optical frame
    (x right, y down, z forward)."""

    symbol = "Mi"


class R(Frame):
    """{R}: the robot base frame."""

    symbol = "R"


class Tool(Frame):
    """{Tool}: the burr centre, z along the drill axis pointing out of the tool."""

    symbol = "Tool"


class Link(Frame):
    """{Link}: one rigid body of the rig (an arm link, the stand) in its own body frame.

    Used for the rig's geometry in recordings; each body's pose in {R} says where it is."""

    symbol = "Link"


class CamRight(Frame):
    """{CamR}: the right camera's optical frame (x right, y down, z forward)."""

    symbol = "CamR"


class Specimen(Frame):
    """{Spec}: a specimen's own frame (its CT scan's RAS millimetres, or its model frame).

    Used by the simulator and by evaluators. No plugin under test sees values in it.
    """

    symbol = "Spec"


F = TypeVar("F", bound=Frame)
A = TypeVar("A", bound=Frame)
B = TypeVar("B", bound=Frame)
C = TypeVar("C", bound=Frame)
