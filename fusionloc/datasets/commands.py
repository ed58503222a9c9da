"""Commands of the datasets area (registered by fusionloc.cli)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    from fusionloc.datasets.synthetic import commands as synthetic

    synthetic.register(app)
