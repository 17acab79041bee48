"""Console output shared by the commands: messages go to stderr, data paths are never markup."""

from __future__ import annotations

from rich.console import Console
from rich.text import Text

console = Console(stderr=True)


def say(label: str, style: str, message: str) -> None:
    # Paths and demo keys like "[demo_1]" are data, not rich markup; long paths must not wrap.
    console.print(Text.assemble((label, style), " ", message), soft_wrap=True)
