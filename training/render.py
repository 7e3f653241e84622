"""A side view of the vehicle as an RGB image (numpy only): the env's ``rgb_array`` render mode.

What SB3's ``VecVideoRecorder`` and gymnasium's ``RecordVideo`` record, so a policy's episodes can
be watched without a ROS graph. The frame shows the 10 m box of Eq. 4.20 around the goal (gray
border), the goal (green cross), the body as a line between its two rotors (black, rotors as
blue squares), and with the tail the tail link from the joint at the body's centre to twice the
joint-to-centre-of-mass distance d' (red; tail angle 0 hangs straight down, thesis 4.4/4.5).
x is to the right and p_y up, so a positive theta (counter-clockwise) tilts the right rotor up,
as in the thesis's figures (SPEC section 6).
"""

from __future__ import annotations

import math

import numpy as np

from sim_node.params import VehicleParams
from sim_node.task import BOX_HALF_WIDTH

FRAME_SIZE = 400  # px, square
_WHITE, _GRAY, _GREEN = (255, 255, 255), (170, 170, 170), (40, 160, 60)
_BLACK, _BLUE, _RED = (20, 20, 20), (40, 90, 220), (210, 50, 40)


def _pixel(x: float, y: float, size: int, span: float) -> tuple[float, float]:
    """(column, row) of the point (x, y) m relative to the goal; the frame spans [-span, span] both ways."""
    scale = (size - 1) / (2.0 * span)
    return (x + span) * scale, (span - y) * scale


def _disc(img: np.ndarray, c: float, r: float, radius: float, color: tuple[int, int, int]) -> None:
    size = img.shape[0]
    c0, c1 = max(int(c - radius), 0), min(int(c + radius) + 1, size)
    r0, r1 = max(int(r - radius), 0), min(int(r + radius) + 1, size)
    if c0 < c1 and r0 < r1:
        img[r0:r1, c0:c1] = color


def _line(img: np.ndarray, p0: tuple[float, float], p1: tuple[float, float], width: float,
          color: tuple[int, int, int]) -> None:
    n = int(math.hypot(p1[0] - p0[0], p1[1] - p0[1])) + 2
    for t in np.linspace(0.0, 1.0, n):
        _disc(img, p0[0] + t * (p1[0] - p0[0]), p0[1] + t * (p1[1] - p0[1]), width / 2, color)


def render_frame(vehicle: VehicleParams, state: np.ndarray, size: int = FRAME_SIZE) -> np.ndarray:
    """The frame of ``state`` (the error state: the goal is the origin) as ``(size, size, 3)`` uint8."""
    x = np.asarray(state, dtype=float)
    span = BOX_HALF_WIDTH * 1.04  # a margin, so that the box border is inside the frame
    img = np.empty((size, size, 3), dtype=np.uint8)
    img[:] = _WHITE
    corners = [(-BOX_HALF_WIDTH, -BOX_HALF_WIDTH), (BOX_HALF_WIDTH, -BOX_HALF_WIDTH),
               (BOX_HALF_WIDTH, BOX_HALF_WIDTH), (-BOX_HALF_WIDTH, BOX_HALF_WIDTH)]
    for a, b in zip(corners, corners[1:] + corners[:1], strict=True):
        _line(img, _pixel(*a, size, span), _pixel(*b, size, span), 1, _GRAY)
    g = 0.15  # m, the goal cross's half size
    _line(img, _pixel(-g, 0.0, size, span), _pixel(g, 0.0, size, span), 2, _GREEN)
    _line(img, _pixel(0.0, -g, size, span), _pixel(0.0, g, size, span), 2, _GREEN)
    if not np.all(np.isfinite(x[:3])):
        return img
    px, py, theta = float(x[0]), float(x[1]), float(x[2])
    d = vehicle.half_span
    left = (px - d * math.cos(theta), py - d * math.sin(theta))
    right = (px + d * math.cos(theta), py + d * math.sin(theta))
    if vehicle.tail and len(x) > 6 and math.isfinite(float(x[6])):
        psi = theta + float(x[6])
        end = (px + 2 * vehicle.tail_com * math.sin(psi), py - 2 * vehicle.tail_com * math.cos(psi))
        _line(img, _pixel(px, py, size, span), _pixel(*end, size, span), 3, _RED)
    _line(img, _pixel(*left, size, span), _pixel(*right, size, span), 3, _BLACK)
    for rotor in (left, right):
        _disc(img, *_pixel(*rotor, size, span), 3.5, _BLUE)
    return img
