"""`mgpp` command line: a thin layer over the subpackages (sim -> data -> ...). Each subcommand's parser and
handler live in mgpp/commands/, grouped by the stage they drive; this module assembles them and turns
errors into exit codes."""

from __future__ import annotations

import argparse
import errno
import os
import sys
import textwrap
import traceback

from mgpp import __version__
from mgpp.commands import data, evaluate, train, view
from mgpp.errors import UserError
from mgpp.sim.gl import gl_setting_problem


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mgpp",
        description=textwrap.dedent(
            """\
            ManiGaussian++ re-implemented: bimanual manipulation on MuJoCo/robosuite.
            Two Franka Pandas, six cameras, RLBench2-style tasks and scripted experts.

            Flow: mgpp collect -> mgpp train -> mgpp eval / render / compare.
            `mgpp quickstart` (make demo) runs all of it at a small scale."""
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"mgpp {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    data.add_tasks_parser(sub)
    data.add_collect_parser(sub)
    train.add_train_parser(sub)
    train.add_release_parser(sub)
    evaluate.add_replay_parser(sub)
    evaluate.add_diagnose_parser(sub)
    data.add_export_parser(sub)
    data.add_import_parser(sub)
    data.add_dataset_parser(sub)
    evaluate.add_eval_parser(sub)
    evaluate.add_render_parser(sub)
    view.add_view_parser(sub)
    evaluate.add_compare_parser(sub)
    evaluate.add_table_parser(sub)
    evaluate.add_curves_parser(sub)
    train.add_quickstart_parser(sub)
    return p


# What the system refuses whatever mgpp does: a full disk or quota, a file over the size limit (ulimit -f,
# the filesystem's), a read-only filesystem, no permission
SYSTEM_REFUSALS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM})


def _system_refusal(e: BaseException) -> str | None:
    """One line for an OSError the system raised on a named file for one of `SYSTEM_REFUSALS` (the user's
    disk, mount or permissions to fix, not a bug in mgpp); None for anything else."""
    if isinstance(e, OSError) and e.errno in SYSTEM_REFUSALS and e.filename is not None:
        return f"{e.filename}: {e.strerror or e}"
    return None


def main(argv: list[str] | None = None) -> int:
    from mgpp.allocator import keep_freed_memory

    keep_freed_memory()  # big tensors stay in the heap between passes (no page-fault storms)
    gl_problem = gl_setting_problem()  # before parsing: checking a task name imports mujoco
    if gl_problem is not None:
        print(f"mgpp: error: {gl_problem}", file=sys.stderr)
        return 2
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # as typed: `mgpp train` keeps it in checkpoints
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except UserError as e:  # a mistake in what was given: one line, no traceback
        print(f"mgpp {args.command}: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (`mgpp dataset inspect DIR | head`): not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit-time flush stays quiet
        return 141  # what a shell reports for a process ended by SIGPIPE
    except Exception as e:  # anything else is ours to fix (keep the traceback), but what the system refused
        refused = _system_refusal(e)
        if refused is not None:
            print(f"mgpp {args.command}: error: {refused}", file=sys.stderr)
            return 2
        traceback.print_exc()
        print(
            f"mgpp {args.command}: internal error (a bug in mgpp {__version__}, not in your input); "
            "please report it with the traceback above",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
