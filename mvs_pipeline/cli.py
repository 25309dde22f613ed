"""Thin command line: ``mvs-recon PHOTOS OUT`` runs every stage; each stage is also a subcommand.

Expected failures (:class:`~mvs_pipeline.errors.MVSError`) become one line on stderr and a non-zero
exit code; tracebacks are for bugs only.
"""

from __future__ import annotations

import sys

import typer

from .commands import eval_app
from .commands.registry import register_all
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
    except Exception as exc:
        code = _usage_error(exc)
        if code is None:
            raise
        return code
    return 0


def _usage_error(exc: Exception) -> int | None:
    """A command-line usage error (an unknown option, a missing argument) as one line on stderr: its exit
    code, or None when ``exc`` is not one. Duck-typed: typer >= 0.20 raises the errors of its own copy of
    click, which are not ``click.ClickException``."""
    message = getattr(exc, "format_message", None)
    code = getattr(exc, "exit_code", None)
    if not callable(message) or not isinstance(code, int):
        return None
    ctx = getattr(exc, "ctx", None)
    path = getattr(ctx, "command_path", None) or "mvs-recon"
    print(f"mvs-recon: error: {message()} (see `{path} --help`)", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
