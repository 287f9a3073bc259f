"""The one Markdown table renderer of the tables, benchmarks and checks."""

from __future__ import annotations


def markdown_table(head: list, rows: list[list], right_from: int | None = None) -> list[str]:
    """The lines of a Markdown table: the header, the separator (columns from `right_from` on right-aligned,
    `---:`), then one line per row; cells are written with `str`."""

    def line(cells: list) -> str:
        return "| " + " | ".join(map(str, cells)) + " |"

    seps = ["---:" if right_from is not None and i >= right_from else "---" for i in range(len(head))]
    return [line(head), "|" + "|".join(seps) + "|", *map(line, rows)]
