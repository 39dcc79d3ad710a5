"""Meshcat helpers. Drake's Meshcat listens on all interfaces by default; the project
binds it to localhost unless the user asks otherwise."""

from __future__ import annotations

import warnings

from pydrake.geometry import Meshcat, MeshcatParams

from scara_drake.errors import ConfigError

LOCAL_HOSTS = ("localhost", "127.0.0.1", "::1")


def start_meshcat(host: str = "localhost", port: int | None = None):
    """A ``pydrake.geometry.Meshcat`` bound to ``host`` (default localhost only).

    Any other host exposes the viewer (and its control sliders) to the network, so it
    warns.
    """
    if not isinstance(host, str) or not host.strip() or host != host.strip():
        # Drake takes '' as every interface, and its URL would still say localhost
        raise ConfigError(f"Meshcat host {host!r}: give an interface name or address (localhost, or 0.0.0.0 "
                          "for every interface, which warns)")
    if host not in LOCAL_HOSTS:
        warnings.warn(f"Meshcat will listen on {host!r}: anyone who can reach this machine can "
                      "open the viewer", stacklevel=2)
    params = MeshcatParams(host=host)
    if port is not None:
        params.port = int(port)
    return Meshcat(params)
