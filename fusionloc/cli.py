"""The command line.  Each stage registers its own commands (``register(app)`` in its ``commands`` module);
heavy imports happen inside the commands so that ``--help`` is instant.

Errors a user can cause (FusionlocError) end in one line on stderr and exit code 2; ``--debug`` shows the
traceback.
"""

from __future__ import annotations

import logging
import sys

import typer

app = typer.Typer(
    name="fusionloc",
    help="Localise a vehicle camera against semantic 3D city models (CityGML LoD2/LoD3) and fuse it with GNSS.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

_STATE = {"debug": False}


@app.callback()
def _main(debug: bool = typer.Option(False, "--debug", help="Show full tracebacks and debug logging."),
          quiet: bool = typer.Option(False, "--quiet", "-q", help="Only warnings and errors.")):
    """fusionloc: city-model camera localisation fused with GNSS.

    Start with `fusionloc demo`, which simulates a street canyon and compares LoD2 with LoD3 and every estimator.
    """
    _STATE["debug"] = debug
    level = logging.DEBUG if debug else (logging.WARNING if quiet else logging.INFO)
    from fusionloc.counted import StderrHandler, capture_library_warnings

    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", handlers=[StderrHandler()])
    for noisy in ("matplotlib", "PIL", "numexpr"):
        logging.getLogger(noisy).setLevel(logging.WARNING)

    capture_library_warnings()  # numpy / OpenCV / PIL warnings counted, not printed per frame


def _register_all() -> None:
    import importlib

    for mod in ("fusionloc.citymodel.commands", "fusionloc.render.commands", "fusionloc.datasets.commands",
                "fusionloc.matching.commands", "fusionloc.viz.commands", "fusionloc.pipeline_commands",
                "fusionloc.datasets.importers.commands", "fusionloc.segmentation.commands"):
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name == mod:  # stage not built yet
                continue
            raise
        m.register(app)


_register_all()


def main() -> None:
    """The command line; the counted warnings' tally is printed as the command ends, also when it fails."""
    from fusionloc.counted import print_summary

    try:
        _run_app()
    finally:
        print_summary()


def _run_app() -> None:
    from fusionloc.errors import FusionlocError

    try:
        app(standalone_mode=False)
    except FusionlocError as e:
        if _STATE["debug"]:
            raise
        print(f"fusionloc: error: {e}", file=sys.stderr)
        sys.exit(2)
    except (typer.Exit, SystemExit) as e:
        code = getattr(e, "exit_code", getattr(e, "code", 0))
        sys.exit(code or 0)
    except KeyboardInterrupt:
        print("fusionloc: interrupted", file=sys.stderr)
        sys.exit(130)
    except Exception as e:  # usage errors (typer vendors click, so match by behaviour, not by class)
        if _STATE["debug"]:
            raise
        if isinstance(e, typer.Abort):
            sys.exit(1)
        if callable(getattr(e, "format_message", None)) and isinstance(getattr(e, "exit_code", None), int):
            ctx = getattr(e, "ctx", None)
            where = ctx.command_path if ctx is not None else "fusionloc"
            if e.format_message():  # empty where the help was shown (a group called without a command)
                print(f"fusionloc: error: {e.format_message()} (see '{where} --help')", file=sys.stderr)
            sys.exit(e.exit_code)
        raise


if __name__ == "__main__":
    main()
