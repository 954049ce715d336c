"""``espin serve PHANTOM``: a resident planner on loopback. The phantom is loaded and prepared once;
the page shows it in 3D and plans where the user clicks (planner/cli/serve_app.py has the API)."""

from __future__ import annotations

import ipaddress
import sys
from pathlib import Path

import uvicorn

from planner.cli.common import add_robot_option, robot_from_args
from planner.cli.serve_app import Resident, create_app
from planner.core.errors import ConfigError

EXAMPLE = ("espin serve phantoms/default.stl                 # then open http://127.0.0.1:8765/\n"
           "  espin serve airway.stl --port 9000")
DEFAULT_PORT = 8765


def add_arguments(p) -> None:
    p.add_argument("phantom", metavar="PHANTOM", help="the airway mesh or label map to plan in (the only file read)")
    p.add_argument("--port", metavar="N", type=int, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT}; 0: any free)")
    p.add_argument("--host", metavar="ADDR", default="127.0.0.1",
                   help="loopback address to bind (default 127.0.0.1; ::1 also; nothing else is accepted)")
    add_robot_option(p)


def loopback_host(host: str) -> str:
    """``host`` when it is a loopback address; ConfigError otherwise (the planner is never exposed)."""
    try:
        if ipaddress.ip_address(host).is_loopback:
            return host
    except ValueError:
        pass
    raise ConfigError(f"--host {host!r}: espin serve binds only to loopback (127.0.0.1 or ::1); use an SSH tunnel "
                      "to reach it from elsewhere")


def check_port(port: int) -> int:
    if not (isinstance(port, int) and 0 <= port <= 65535):
        raise ConfigError(f"--port {port!r}: a TCP port is 0-65535")
    return port


def server(args) -> uvicorn.Server:
    """The uvicorn server for ``args`` (phantom loaded and prepared; not started)."""
    host, port = loopback_host(args.host), check_port(args.port)
    path = Path(args.phantom)
    if not path.is_file():
        raise ConfigError(f"phantom {path} not found")
    resident = Resident(path, robot_from_args(args))
    config = uvicorn.Config(create_app(resident), host=host, port=port, log_level="warning", access_log=False)
    return uvicorn.Server(config)


def run(args) -> int:
    srv = server(args)
    print(f"espin serve: {args.phantom} on http://{srv.config.host}:{srv.config.port}/ (Ctrl-C stops)", file=sys.stderr)
    srv.run()
    return 0
