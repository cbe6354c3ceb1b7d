"""The tools' command line: argparse whose bad input is one line on stderr and exit 2 (`common.fail`), as in the
training scripts.

    from benchmarks.cli import ArgumentParser
"""

import argparse

from common import fail


class ArgumentParser(argparse.ArgumentParser):
    """argparse for the tools in benchmarks/: bad input is one line and exit 2 (`fail`), as in the scripts."""

    def error(self, message):
        fail(f"{self.prog}: {message}")
