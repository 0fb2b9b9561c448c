"""Rendered error of the baselines and STBN: `stbn evaluate dither` and `stbn evaluate ao`
at their defaults (64x64x32 masks, 64 frames), still and moving camera.

    python bench/evaluate.py

Runs the installed command and keeps its tables (with its wall and CPU time and the
load average) in the "evaluate" section of bench/RESULTS.md. Its progress lines are
passed through to stderr as it runs and left out of the notes.
"""
import os
import pathlib
import resource
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from results import write_section  # noqa: E402

STBN = str(pathlib.Path(sys.executable).with_name("stbn"))


def cpu_seconds():
    u = resource.getrusage(resource.RUSAGE_CHILDREN)
    return u.ru_utime + u.ru_stime


def run(scene):
    """(stdout, the notes: stderr less its indented progress lines, wall s, CPU s)."""
    t0, c0 = time.perf_counter(), cpu_seconds()
    notes = []
    with tempfile.TemporaryFile("w+") as out:
        p = subprocess.Popen([STBN, "evaluate", scene], stdout=out, stderr=subprocess.PIPE, text=True)
        for line in p.stderr:
            sys.stderr.write(line)
            if not line[:1].isspace():
                notes.append(line.rstrip("\n"))
        if p.wait():
            raise SystemExit(f"stbn evaluate {scene} failed (exit {p.returncode})")
        out.seek(0)
        return out.read(), notes, time.perf_counter() - t0, cpu_seconds() - c0


def main():
    parts = []
    for scene in ("dither", "ao"):
        stdout, notes, wall, cpu = run(scene)
        load = os.getloadavg()
        text = "".join(f"    {line}\n" for line in notes)
        parts.append(f"`stbn evaluate {scene}` ({wall:.0f} s wall, {cpu:.0f} s CPU; load "
                     f"average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min) "
                     f"at the end on {os.cpu_count()} cores):\n\n"
                     f"```\n{stdout}```\n\n" + (f"Notes:\n\n{text}\n" if text else ""))
    body = "\n".join(parts) + ("RMSE per frame (@N: after N frames; mean last D: the mean over "
                               "the last 32 frames). Lower is better. The figures do not depend "
                               "on the machine or its load; the times do.")
    write_section("evaluate", "Rendered error: dithering and AO under blur + EMA", body)


if __name__ == "__main__":
    main()
