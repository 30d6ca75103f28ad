"""``aeromap serve``: the web app over the flights of a folder."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from aeromap.cli.common import port as tcp_port


def serve_cmd(root: Path = typer.Option(Path("."), "--root", help="Folder of flights to serve (nothing outside it)."),
              host: str = typer.Option("127.0.0.1", help="Address to listen on; beyond loopback a token is required."),
              port: int = typer.Option(8080, parser=tcp_port(), help="TCP port."),
              status_port: int = typer.Option(None, parser=tcp_port(),
                                              help="The recorder's --status-port on this machine (Live page)."),
              token: str = typer.Option(None, help="Token to require (default: a new one when not on loopback).")):
    """Flights, configurations, processing, plots, the point cloud and the live recorder in a browser."""
    import uvicorn

    from aeromap.field.bridge import is_loopback
    from aeromap.web.app import LOOPBACK_NAMES, create_app, new_token

    con = Console(stderr=True)
    local = is_loopback(host)
    if token is None and not local:
        token = new_token()
    app = create_app(root, token=token, hosts=LOOPBACK_NAMES | {host.strip("[]")} if local else None,
                     status_url=f"http://127.0.0.1:{status_port}/status" if status_port else None)
    shown = f"[{host}]" if ":" in host else host
    con.print(f"aeromap: serving {root.resolve()} on http://{shown}:{port}/", highlight=False, soft_wrap=True)
    if token:
        con.print(f"token: {token}  (the page asks for it once)", highlight=False, soft_wrap=True)
    uvicorn.run(app, host=host, port=port, log_level="warning", access_log=False)
