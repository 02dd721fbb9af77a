"""``python -m sysid_jms``: the same as the ``sysid-jms`` console script."""

from __future__ import annotations

from .cli import console_main

__all__: list[str] = []

if __name__ == "__main__":
    console_main()
