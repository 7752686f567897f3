"""The tip marker's pose in the frame it is measured in: the tracker's, or a reference tool's.

Without a reference tool the tip marker's pose is the tracker's report, in the tracker frame T.
With a reference tool fixed to the robot's base (``[tracker] reference_rom``) it is the tip
marker's pose relative to that tool, in the reference frame R::

    p_rel = R_ref^T (p_tip - t_ref)        q_rel = q_ref^-1 q_tip

(p mm, q = (q0, qx, qy, qz) unit quaternions, scalar first; (R_ref, t_ref) = (q_ref, p_ref) the
reference tool's pose in T, (p_tip, q_tip) the tip marker's). A camera that moves changes both
tools' poses in T by the same rigid motion, which cancels here: the robot's frame, registered
to R, stays where it is. Registration, the tip filter, the monitor and the pool all take this
pose; a frame whose reference tool is missing is a missing frame, as one whose tip marker is.

:class:`ToolFrames` reads a tracking reply by the tools' port handles
(``firmware_bridge.ndi.tools.ToolHandles``), never by the order of the reply's handles, and
writes the pose into preallocated arrays: nothing is allocated per frame (the control loop
calls it every tick).
"""

from __future__ import annotations

import math
from enum import IntEnum
from typing import Any

import numpy as np

from firmware_bridge.ndi.tools import ToolHandles

__all__ = ["ToolFrames", "ToolRead", "relative_pose"]


class ToolRead(IntEnum):
    """What :meth:`ToolFrames.read` found in a reply."""

    OK = 0  # the tip's pose is in ``position`` / ``quaternion``
    NOT_LISTED = 1  # the reply does not list the tip tool: no frame of it to date
    TIP_MISSING = 2  # the tip marker is missing (hidden, out of view, no pose)
    REFERENCE_MISSING = 3  # the tip is seen, the reference tool is not: a missing frame too


def relative_pose(p_tip: Any, q_tip: Any, p_ref: Any, q_ref: Any, out_p: np.ndarray,
                  out_q: np.ndarray) -> None:
    """The tip marker's pose in the reference tool's frame, from both tools' poses in T.

    ``p_tip``, ``p_ref`` (3,) mm and ``q_tip``, ``q_ref`` (4,) (q0, qx, qy, qz; rotation
    T <- tool), any sequences of floats. Writes p_rel = R_ref^T (p_tip - p_ref) (mm) into
    ``out_p`` (3,) and q_rel = q_ref^-1 q_tip (normalised, q0 >= 0; rotation R <- tip marker)
    into ``out_q`` (4,). Allocates no array. A reference quaternion of zero norm gives NaN.
    """
    rw, rx, ry, rz = float(q_ref[0]), float(q_ref[1]), float(q_ref[2]), float(q_ref[3])
    n = math.sqrt(rw * rw + rx * rx + ry * ry + rz * rz)
    if not n > 0.0:
        out_p.fill(math.nan)
        out_q.fill(math.nan)
        return
    rw, rx, ry, rz = rw / n, -rx / n, -ry / n, -rz / n  # the conjugate: R <- T
    dx = float(p_tip[0]) - float(p_ref[0])
    dy = float(p_tip[1]) - float(p_ref[1])
    dz = float(p_tip[2]) - float(p_ref[2])
    # rotate d by the conjugate: d + 2 w (u x d) + 2 u x (u x d), u = (rx, ry, rz)
    cx = ry * dz - rz * dy
    cy = rz * dx - rx * dz
    cz = rx * dy - ry * dx
    out_p[0] = dx + 2.0 * (rw * cx + ry * cz - rz * cy)
    out_p[1] = dy + 2.0 * (rw * cy + rz * cx - rx * cz)
    out_p[2] = dz + 2.0 * (rw * cz + rx * cy - ry * cx)
    tw, tx, ty, tz = float(q_tip[0]), float(q_tip[1]), float(q_tip[2]), float(q_tip[3])
    w = rw * tw - rx * tx - ry * ty - rz * tz
    x = rw * tx + rx * tw + ry * tz - rz * ty
    y = rw * ty - rx * tz + ry * tw + rz * tx
    z = rw * tz + rx * ty - ry * tx + rz * tw
    m = math.sqrt(w * w + x * x + y * y + z * z)
    if not m > 0.0:
        out_q.fill(math.nan)
        return
    if w < 0.0:
        m = -m
    out_q[0], out_q[1], out_q[2], out_q[3] = w / m, x / m, y / m, z / m


class ToolFrames:
    """Reads the tip marker's pose, in the frame it is measured in, from tracking replies.

    ``tools``: the port handles of the tip and (optionally) the reference tool; None reads the
    first tool of each reply as the tip (one tool in view, no reference: tests and old
    callers). After :meth:`read` returned ``OK``, :attr:`position` (3,) mm and
    :attr:`quaternion` (4,) hold the pose (frame T without a reference, R with one) and
    :attr:`tip` the tip's ``HandleState`` as the tracker reported it (frame T);
    :attr:`frame_number` is the tip's frame number whenever the reply lists the tip, and
    :attr:`out_of_volume` whether the tip or the reference tool is flagged outside the
    measurement volume. One instance belongs to one thread.
    """

    def __init__(self, tools: ToolHandles | None = None) -> None:
        self.tools = tools
        self.position = np.full(3, math.nan)
        self.quaternion = np.full(4, math.nan)
        self.frame_number = 0
        self.tip: Any = None  # the tip's HandleState in the last reply (None: not listed)
        self.reference: Any = None  # the reference tool's (None: none, or not listed)
        self.reference_missing = 0  # frames whose tip was seen and whose reference was not

    @property
    def frame(self) -> str:
        """``"reference"`` when the tip is measured relative to a reference tool, else
        ``"tracker"``."""
        return "tracker" if self.tools is None else self.tools.frame

    @property
    def out_of_volume(self) -> bool:
        """The last reply flags the tip or the reference tool outside the volume."""
        return bool((self.tip is not None and self.tip.out_of_volume)
                    or (self.reference is not None and self.reference.out_of_volume))

    def read(self, reply: Any) -> ToolRead:
        """Take the tip's pose from ``reply`` (a ``TrackingReply``), by the tools' handles."""
        tools = self.tools
        if tools is None:
            hs = reply.handles
            h = hs[0] if hs else None
        else:
            h = reply.handle(tools.tip)
        self.tip = h
        self.reference = None
        if h is None:
            return ToolRead.NOT_LISTED
        self.frame_number = h.frame_number
        if not _seen(h):
            return ToolRead.TIP_MISSING
        ref_handle = None if tools is None else tools.reference
        if ref_handle is None:
            p, q = h.position_mm, h.quaternion
            out_p, out_q = self.position, self.quaternion
            out_p[0], out_p[1], out_p[2] = p[0], p[1], p[2]
            out_q[0], out_q[1], out_q[2], out_q[3] = q[0], q[1], q[2], q[3]
            return ToolRead.OK
        ref = self.reference = reply.handle(ref_handle)
        if ref is None or not _seen(ref):
            self.reference_missing += 1
            return ToolRead.REFERENCE_MISSING
        relative_pose(h.position_mm, h.quaternion, ref.position_mm, ref.quaternion,
                      self.position, self.quaternion)
        if not math.isfinite(self.position[0]):
            self.reference_missing += 1
            return ToolRead.REFERENCE_MISSING
        return ToolRead.OK


def _seen(h: Any) -> bool:
    """The handle reports a finite pose (not missing, not disabled)."""
    return (not h.missing and h.position_mm is not None and h.quaternion is not None
            and math.isfinite(h.position_mm[0]))
