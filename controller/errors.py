"""The controller's exceptions: one root, each also a matching builtin."""

from __future__ import annotations


class ControllerError(Exception):
    """Root of every error raised by :mod:`controller`."""


class ConfigurationError(ControllerError, ValueError):
    """A controller setting outside what the controller allows; the message names it."""
