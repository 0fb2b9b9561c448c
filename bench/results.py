"""Shared by the bench scripts: print a table and keep it in bench/RESULTS.md.

Each script owns one section of RESULTS.md (between its markers) and replaces only
that, so benches can run separately.
"""
import os
import pathlib
import platform
import resource
import sys
import time

RESULTS = pathlib.Path(__file__).resolve().parent / "RESULTS.md"


def peak_rss_mib():
    """Peak resident memory of this process and its finished children, MiB."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 1024.0


def table(headers, rows):
    """A Markdown table as text."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def write_section(name, title, body):
    """Print body and store it as section `name` of RESULTS.md."""
    print(body)
    stamp = (f"_{time.strftime('%Y-%m-%d %H:%M')} on {platform.machine()}, "
             f"{os.cpu_count()} cores, Python {sys.version.split()[0]}_")
    section = f"<!-- {name} -->\n## {title}\n\n{stamp}\n\n{body}\n<!-- /{name} -->"
    text = RESULTS.read_text() if RESULTS.exists() else "# Benchmark results\n"
    start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    if start in text and end in text:
        text = text[:text.index(start)] + section + text[text.index(end) + len(end):]
    else:
        text = text.rstrip() + "\n\n" + section + "\n"
    RESULTS.write_text(text)
