"""Generated README sections: the text between `<!-- TAG:begin -->` and `<!-- TAG:end -->` is replaced by a table
that a script wrote from its own JSON (tables are never typed by hand)."""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from isosr_addon.atomic import write_text_atomic  # noqa: E402


def replace_block(path: str, tag: str, body: str) -> None:
    text = open(path).read()
    begin, end = f"<!-- {tag}:begin -->", f"<!-- {tag}:end -->"
    if begin not in text or end not in text:
        raise SystemExit(f"{path} has no {begin} ... {end} block")
    head, rest = text.split(begin, 1)
    write_text_atomic(path, head + begin + "\n" + body.strip() + "\n" + end + rest.split(end, 1)[1])
