"""
Subcommands of the ``ocr`` command line tool.

Each module defines ``add_arguments(parser)`` and ``run(args) -> int``; its docstring's
first line is the help text.
"""
