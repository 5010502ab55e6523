"""The `companion` command.

The flight program (detection, prediction, control and the mission, flown
over MAVLink) is built in the next steps of the project; until then this
command only reports its version, so that the console script and the
package layout are in place.
"""
from __future__ import annotations

import argparse
from importlib.metadata import PackageNotFoundError, version


def _version() -> str:
    try:
        return version("moving-platform-landing")
    except PackageNotFoundError:
        return "unknown (not installed)"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="companion",
        description="Companion-computer program that lands a multicopter on a moving platform.",
    )
    parser.add_argument("--version", action="version", version=f"companion {_version()}")
    parser.parse_args(argv)
    parser.print_help()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
