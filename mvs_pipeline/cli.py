"""Thin command line: ``mvs-recon PHOTOS OUT`` runs every stage; each stage is also a subcommand.

Expected failures (:class:`~mvs_pipeline.errors.MVSError`) become one line on stderr and a non-zero
exit code; tracebacks are for bugs only.
"""

from __future__ import annotations

import sys

import typer

from .commands import eval_app, register_all
from .errors import MVSError

app = typer.Typer(
    name="mvs-recon",
    help="Photos to a 3D point cloud and mesh with MVSTER. `mvs-recon PHOTOS OUT` runs every stage.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
app.add_typer(eval_app, name="eval")
register_all(app)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``mvs-recon`` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    # a command registered without an explicit name takes its function's name, as typer does
    commands = {c.name or c.callback.__name__.replace("_", "-") for c in app.registered_commands}
    commands |= {g.name for g in app.registered_groups}
    if args and not args[0].startswith("-") and args[0] not in commands and "run" in commands:
        args = ["run", *args]
    try:
        app(args=args, prog_name="mvs-recon", standalone_mode=False)
    except MVSError as exc:
        print(f"mvs-recon: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("mvs-recon: interrupted; finished work is kept, rerun the same command to resume",
              file=sys.stderr)
        return 130
    except typer.Exit as exc:
        return exc.exit_code
    except typer.Abort:
        return 1
    except Exception as exc:  # click usage errors
        import click

        if isinstance(exc, click.ClickException):
            exc.show()
            return exc.exit_code
        raise
    return 0


if __name__ == "__main__":
    sys.exit(main())
