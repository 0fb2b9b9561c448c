"""What every command module shares: the parser that reports errors as one line, the
flags of the spec fields, the progress display and the output check. The command
modules (cli, remote, scene_cli, evaluate) import this; cli imports them to register
their subcommands, so no module imports its own importer."""
import argparse
import pathlib
import sys
import time

from stbn import spec as specs


class UsageError(Exception):
    """Bad command line: printed as one line, exit code 2."""


class Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def _lenient_number(text):
    """Flags arrive as text; numbers become numbers, anything else stays text so that
    the spec check reports it with the field name and the allowed range."""
    for convert in (int, float):
        try:
            return convert(text)
        except ValueError:
            pass
    return text


def _flag(name):
    return "--" + name.replace("_", "-")


def add_spec_flags(parser, kind):
    """One flag per spec field of `kind` (plus aliases such as --sigma), but no filter
    flags for the baselines, which refuse any filter. A field whose default is None
    (filled in from others) says its default in its own help."""
    from stbn.fields import FILTER
    from stbn.kinds import BASELINES
    skipped = {f.name for f in FILTER} if kind in BASELINES else set()
    fields = [f for f in specs.fields_of(kind) if f.name not in skipped]
    names = {f.name for f in fields}
    for f in fields:
        shown = "x".join(map(str, f.default)) if isinstance(f.default, list) else f.default
        parser.add_argument(_flag(f.name), dest=f.name, default=None, metavar=f.metavar,
                            help=f.help if f.default is None else f"{f.help} (default {shown})")
    for alias, targets in specs.ALIASES.items():
        if all(t in names for t in targets):
            parser.add_argument(_flag(alias), dest=alias, default=None, metavar="S",
                                help=f"sets {' and '.join(targets)}")


def spec_from_args(kind, args):
    """The raw spec dict from parsed flags (only those given)."""
    raw = {"kind": kind}
    names = [f.name for f in specs.fields_of(kind)] + list(specs.ALIASES)
    for name in names:
        value = getattr(args, name, None)
        if value is not None:
            raw[name] = value if name == "size" else _lenient_number(value)
    return raw


PROGRESS_SECONDS = 5.0      # between progress lines when stderr is not a terminal


class ProgressBar:
    """One tqdm bar on stderr per phase; where stderr is not a terminal (a log, a CI
    job), a plain line every PROGRESS_SECONDS instead. A total of 0: not known yet
    (a counter)."""

    def __init__(self, enabled=True):
        self.enabled, self.bar, self.phase = enabled, None, None
        self.last_line = time.monotonic()

    def __call__(self, phase, done, total):
        if not self.enabled:
            return
        if not sys.stderr.isatty():
            now = time.monotonic()
            if now - self.last_line >= PROGRESS_SECONDS:
                self.last_line = now
                count = f"{done}/{total} ({100 * done / total:.0f}%)" if total else str(done)
                print(f"stbn: {phase} {count}", file=sys.stderr, flush=True)
            return
        from tqdm import tqdm
        if phase != self.phase:
            self.close()
            self.phase = phase
            self.bar = tqdm(total=total, desc=f"{phase:>10}", file=sys.stderr, unit="",
                            unit_scale=True, mininterval=0.25, leave=False,
                            disable=None)   # None: only on a terminal
        self.bar.total = max(total, done) if total else None     # 0: a counter, no total yet
        self.bar.n = done
        self.bar.refresh()

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def check_output(path, flag="--output"):
    """-o (or flag) must be a folder or not exist yet (checked before any work)."""
    path = pathlib.Path(path)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{flag}: {path} exists and is not a folder")


def flag_error(error, kind):
    """A SpecError of a spec given by flags, as the CLI shows it: its field as the flag
    typed (--time-budget, not time_budget); other errors as they are."""
    names = {f.name for f in specs.fields_of(kind)} | set(specs.ALIASES)
    return UsageError(f"{_flag(error.field)}: {error.message}") if error.field in names else error
