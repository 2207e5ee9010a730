"""Typed errors. Each message names the field or thing at fault and says what to do."""

from __future__ import annotations


class NsiJaxError(Exception):
    """Base class of every error nsi_jax raises on purpose."""


class RobotModelError(NsiJaxError, ValueError):
    """A robot model or its metadata cannot be used (unknown name, bad MJCF, missing site...)."""


class RobotFileNotFoundError(RobotModelError, FileNotFoundError):
    """The robot model file (or its metadata) does not exist."""


class ConfigError(NsiJaxError, ValueError):
    """A configuration value (gains, spec, option) is invalid; the message names the field."""


class DistributedError(NsiJaxError, RuntimeError):
    """A multi-process run cannot start or go on (coordinator unreachable, a process failed);
    the message names the option (``--coordinator``, ...) and what to check."""


class LogError(NsiJaxError, ValueError):
    """A robot log cannot be used (missing or misnamed column, NaN, uneven time, too short);
    the message names the column and what to do."""
