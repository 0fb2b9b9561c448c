"""Rendered error of the baselines and STBN: `stbn evaluate dither` and `stbn evaluate ao`
at their defaults (64x64x32 masks, 64 frames), still and moving camera.

    python bench/evaluate.py

Runs the installed command and keeps its tables (and the wall time) in the "evaluate"
section of bench/RESULTS.md.
"""
import pathlib
import subprocess
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from results import write_section  # noqa: E402

STBN = str(pathlib.Path(sys.executable).with_name("stbn"))


def main():
    parts = []
    for scene in ("dither", "ao"):
        t0 = time.perf_counter()
        r = subprocess.run([STBN, "evaluate", scene], capture_output=True, text=True, check=True)
        notes = "".join(f"    {line}\n" for line in r.stderr.splitlines())
        parts.append(f"`stbn evaluate {scene}` ({time.perf_counter() - t0:.0f} s wall):\n\n"
                     f"```\n{r.stdout}```\n\n" + (f"Notes:\n\n{notes}\n" if notes else ""))
    body = "\n".join(parts) + ("RMSE per frame (@N: after N frames; mean last D: the mean over "
                               "the last 32 frames). Lower is better.")
    write_section("evaluate", "Rendered error: dithering and AO under blur + EMA", body)


if __name__ == "__main__":
    main()
