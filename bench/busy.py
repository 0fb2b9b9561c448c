"""The scalar command's default against one PoCL thread, on a quiet and a busy machine.

Each case runs `stbn generate scalar` as users do, alternating the default and
POCL_MAX_PTHREAD_COUNT=1, REPEATS times, beside competing work started before the run
and stopped after it: nothing; a busy loop (one core taken); two busy loops (both
cores); an OpenBLAS job on two threads (matrix products, as an OpenMP program runs);
two `stbn generate` of the same spec at once (as a service with two workers runs them:
the wall time until both are done). The ratio is the default's median wall time over
one thread's; the target is <= 1.10 in every case. Same bytes: the sha256 of every
run's mask.npy.
Usage: python bench/busy.py [--sizes 128x128x64,256x256x64] [--repeats 3]
"""
import hashlib
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from results import compile_package, table, write_section  # noqa: E402

SPIN = "while True: pass"
BLAS = ("import numpy as np\na = np.random.default_rng(0).random((1500, 1500))\n"
        "while True: a @ a")
LOADS = {"quiet": [], "one busy loop": [SPIN], "two busy loops": [SPIN, SPIN],
         "OpenBLAS on 2 threads": [BLAS]}


def _command():
    script = os.path.join(os.path.dirname(sys.executable), "stbn")
    return [script] if os.path.exists(script) else [sys.executable, "-m", "stbn.client.cli"]


def _start(size, out, threads):
    env = dict(os.environ)
    env.pop("POCL_MAX_PTHREAD_COUNT", None)
    if threads:
        env["POCL_MAX_PTHREAD_COUNT"] = str(threads)
    return subprocess.Popen([*_command(), "generate", "scalar", "--size", size, "--format", "npy",
                             "-o", out, "-q"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)


def timed(size, threads, together):
    """Wall s until `together` runs started at once are done, their sha256s and the
    first one's core switches."""
    with tempfile.TemporaryDirectory() as tmp:
        outs = [os.path.join(tmp, str(i)) for i in range(together)]
        t = time.perf_counter()
        procs = [_start(size, out, threads) for out in outs]
        for p in procs:
            if p.wait() != 0:
                raise SystemExit(p.stderr.read().decode())
        wall = time.perf_counter() - t
        hashes = {hashlib.sha256(pathlib.Path(o, "mask.npy").read_bytes()).hexdigest() for o in outs}
        record = json.loads(pathlib.Path(outs[0], "mask.json").read_text())
        return wall, hashes, record["engine"].get("core_switches", [])


def case(size, load, repeats):
    together = 2 if load == "two stbn at once" else 1
    env = {k: v for k, v in os.environ.items() if not k.startswith("OPENBLAS")}
    env["OPENBLAS_NUM_THREADS"] = "2"
    walls, hashes, switches = {0: [], 1: []}, set(), []
    for _ in range(repeats):
        for threads in (0, 1):                 # 0: the default
            others = [subprocess.Popen([sys.executable, "-c", code], env=env)
                      for code in LOADS.get(load, [])]
            try:
                time.sleep(0.5 if others else 0)   # the competitors up to speed
                wall, got, sw = timed(size, threads, together)
            finally:
                for p in others:
                    p.kill()
                    p.wait()
            walls[threads].append(wall)
            hashes |= got
            if not threads:
                switches.append(sw)
    default, one = statistics.median(walls[0]), statistics.median(walls[1])
    return [size, load, f"{default:.2f}", f"{one:.2f}", f"{default / one:.2f}",
            "yes" if default / one <= 1.10 else "NO", str(len(hashes) == 1),
            "; ".join(str(s) for s in switches)]


def main():
    args = sys.argv[1:]
    sizes = (args[args.index("--sizes") + 1] if "--sizes" in args else "128x128x64").split(",")
    repeats = int(args[args.index("--repeats") + 1]) if "--repeats" in args else 3
    compile_package()
    timed("16x16x4", 0, 1)                     # kernels built before the first timed run
    rows = []
    for size in sizes:
        for load in [*LOADS, "two stbn at once"]:
            rows.append(case(size, load, repeats))
            print(" | ".join(rows[-1]), flush=True)
    body = table(["size", "competing work", f"default wall s (median of {repeats})",
                  "one thread wall s", "default / one thread", "<= 1.10", "same bytes",
                  "default's core switches [step, cores], per run"], rows)
    body += ("\n\nDefault and one thread alternate run by run. \"two stbn at once\": the wall "
             "time until both are done, both default or both one thread.")
    write_section("busy", "Default against one thread, quiet and busy (`bench/busy.py`)", body)


if __name__ == "__main__":
    main()
