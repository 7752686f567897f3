"""OpenIGTLink interface (3D Slicer, SlicerIGT, PLUS): an :class:`IgtlServer` streams the tip
and the commanded target as TRANSFORM messages and takes target tip positions from one client.
docs/igtl.md is the reference. The protocol is pyigtl's (``firmware_bridge.igtl.messages``); the
transport is ours (``firmware_bridge.igtl.server``)."""

from __future__ import annotations

from firmware_bridge.igtl.server import (
    DEFAULT_HOST,
    DEFAULT_PORT,
    IgtlError,
    IgtlServer,
    IgtlStats,
    parse_igtl_address,
)

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "IgtlError", "IgtlServer", "IgtlStats",
           "parse_igtl_address"]
