"""``python -m aeromap``: the ``aeromap`` command."""

from aeromap.cli.main import app

app(prog_name="aeromap")
