"""The `merge-study` command. Each sub-module registers its own commands on `app`."""

from __future__ import annotations

import typer

app = typer.Typer(
    name="merge-study",
    help="Run the double-lane-merge user study (Bansal et al., IROS 2018) end to end.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # Plain (click-style) help: the rich panels give every flag a value type ("--help <bool>") and
    # read "[m]" in a help text as markup.
    rich_markup_mode=None,
)


@app.callback()
def _root() -> None:
    """Run the double-lane-merge user study (Bansal et al., IROS 2018) end to end."""


def _register() -> None:
    # Imported for their side effect of adding commands to `app`; one module per area.
    from server.cli import (  # noqa: F401
        admin_cmd,
        analysis_cmd,
        bot_cmd,
        calibrate_cmd,
        db_cmd,
        plan_cmd,
        power_cmd,
        replay_cmd,
        serve_cmd,
        simulate_cmd,
    )


def main() -> None:
    _register()
    app()
