"""The guard against starting grain's worker processes from a script's unguarded top level.

grain starts workers with ``spawn``, which re-runs the main script in every worker; a pipeline built and iterated at
the script's top level would then hang instead of failing. ``check_main_guard`` runs when the first batch is
requested and turns that into one error naming the script and line. Its own module: the pipeline calls it, and it
needs nothing of the package.
"""

from __future__ import annotations


class MainGuardError(RuntimeError):
    """Worker processes started from a script's top level without ``if __name__ == "__main__":``."""


def check_main_guard() -> None:
    """Refuses to start worker processes from unguarded top-level code of the main script.

    grain starts workers with ``spawn``, which re-runs the main script in every worker; unguarded code there builds
    the pipeline again, its workers cannot start (Python forbids it during bootstrap) and the parent waits forever.
    Checked when the first batch is requested (that starts the workers): in the parent, the top-level line that is
    running against the script's ``__main__`` blocks, and, as a backstop, in a worker that is bootstrapping.
    """
    import multiprocessing
    import sys

    hint = ("put the code that builds and iterates the pipeline under `if __name__ == \"__main__\":` "
            "(worker processes re-run the main script), or use num_workers=0")
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        raise MainGuardError(f"a worker process is re-running the main script's top level: {hint}")
    main = sys.modules.get("__main__")
    main_file = getattr(main, "__file__", None)
    if not main_file or not main_file.endswith(".py"):
        return
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_code.co_name == "<module>" and frame.f_globals.get("__name__") == "__main__":
            if not _inside_main_block(main_file, frame.f_lineno):
                raise MainGuardError(f"{main_file}, line {frame.f_lineno}: the pipeline starts worker processes "
                                     f"from the script's top level: {hint}")
            return
        frame = frame.f_back


def _inside_main_block(path: str, line: int) -> bool:
    """Whether ``line`` of the script at ``path`` lies in a module-level ``if __name__ == "__main__":`` block."""
    import ast

    try:
        with open(path, encoding="utf-8") as f:
            tree = ast.parse(f.read())
    except (OSError, SyntaxError, UnicodeDecodeError):
        return True  # cannot tell: do not block
    for node in tree.body:
        if isinstance(node, ast.If) and isinstance(node.test, ast.Compare) and len(node.test.comparators) == 1:
            sides = [node.test.left, node.test.comparators[0]]
            names = {n.id for n in sides if isinstance(n, ast.Name)}
            values = {n.value for n in sides if isinstance(n, ast.Constant)}
            if names == {"__name__"} and values == {"__main__"} and isinstance(node.test.ops[0], ast.Eq):
                if node.body[0].lineno <= line <= (node.end_lineno or line):
                    return True
    return False
