"""
The ``ocr`` command line tool: offline simulation, fitting, recognition and benchmarks.

Subcommands live in :mod:`ocr_nodes.commands`, one module each, imported only when used so
that ``ocr --help`` stays fast.
"""
import argparse
import importlib
import sys

# subcommand name -> module ocr_nodes.commands.<name with '-' as '_'>
COMMANDS = (
    'simulate',
    'sweep',
    'report-forward',
    'fit',
    'fit-batch',
    'fit-library',
    'report-ioc',
    'recognize',
    'make-demo-bags',
    'report-recognition',
    'fit-noise',
    'bench',
)


def _module(name):
    return importlib.import_module('ocr_nodes.commands.' + name.replace('-', '_'))


def _help_line(name):
    try:
        doc = _module(name).__doc__ or ''
    except ImportError:
        return '(not available in this build)'
    lines = [line.strip() for line in doc.strip().splitlines() if line.strip()]
    return lines[0] if lines else ''


def build_parser(argv):
    """Build the parser; only the chosen subcommand's module is imported."""
    parser = argparse.ArgumentParser(
        prog='ocr', description='Optimal-control recognition of human arm actions.')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    chosen = next((a for a in argv if not a.startswith('-')), None)
    for name in COMMANDS:
        if name == chosen:
            module = _module(name)
            p = sub.add_parser(name, help=_help_line(name), description=module.__doc__,
                               formatter_class=argparse.RawDescriptionHelpFormatter)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
        else:
            sub.add_parser(name, help=_help_line(name) if chosen is None else None,
                           add_help=False)
    return parser


def main(argv=None):
    """Entry point of the ``ocr`` console script."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, '_run', None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


if __name__ == '__main__':
    sys.exit(main())
