"""``python tests/_cli_batch.py CALLS.json``: many ``python -m MODULE ARGS`` runs in one
Python process, for command lines that end on bad input before anything trains.

Each call runs its module as ``__main__`` (``runpy``, its ``sys.exit(main())``
included) with its own ``sys.argv``, environment additions, stdout and stderr;
an exception that escapes the module is printed as the traceback Python would
print, so "no traceback" is checked as it is for a process of its own. The
exit codes and both streams are written to ``CALLS.json.out`` as JSON.
"""

import contextlib
import io
import json
import os
import runpy
import sys
import traceback


def _exit_code(code) -> int:
    """The exit status ``sys.exit(code)`` gives a process."""
    if code is None:
        return 0
    return code if isinstance(code, int) else 1


def run(module: str, argv: list[str], env: dict[str, str]) -> dict:
    saved_env, saved_argv = dict(os.environ), sys.argv
    os.environ.update(env)
    sys.argv = [module, *argv]
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            runpy.run_module(module, run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as exc:
            code = _exit_code(exc.code)
        except BaseException:  # what would end the process with a traceback
            traceback.print_exc()
            code = 1
    os.environ.clear()
    os.environ.update(saved_env)
    sys.argv = saved_argv
    return {"returncode": code, "stdout": out.getvalue(), "stderr": err.getvalue()}


if __name__ == "__main__":
    path = sys.argv[1]
    with open(path) as f:
        calls = json.load(f)
    results = [run(c["module"], c["argv"], c["env"]) for c in calls]
    with open(path + ".out", "w") as f:
        json.dump(results, f)
