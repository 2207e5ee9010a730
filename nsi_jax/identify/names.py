"""The names ``identify`` accepts, importable without numpy (the parser is built before jax
and numpy start)."""

GRAVITY_MODES = ("added-by-robot", "in-command")
GROUPS = ("payload_mass", "payload_com", "friction", "damping", "offset")
# default free groups: the offset is frozen, because on a log that holds one pose it is
# confounded with the payload's gravity (both a constant torque); free it with --free
DEFAULT_FREE = ("payload_mass", "payload_com", "friction", "damping")
