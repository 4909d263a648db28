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


def add_table_args(ap, tag: str) -> None:
    """--table JSON (print the table of a run instead of running), --readme FILE and --tag TAG (write it there)."""
    ap.add_argument("--table", metavar="JSON", help="print the markdown table of a JSON this script wrote")
    ap.add_argument("--readme", help="write the table into this file's <!-- TAG:begin/end --> block")
    ap.add_argument("--tag", default=tag, help=f"the README block (default {tag})")


def emit_table(args, text: str) -> None:
    """Print a script's table, and write it into --readme's --tag block when given."""
    if args.readme:
        replace_block(args.readme, args.tag, text)
    print(text)
